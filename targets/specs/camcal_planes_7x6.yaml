# CamCal's default calibration object (manual §4.4): two orthogonal planes, each with a
# regular grid of 7x6 disks; origin at the upper-left corner of the object.
# Written in mm, as CamCal's setup files are; converted to metres when read.
format: rigcal-target
version: 1
kind: camcal_planes
name: camcal_planes_7x6
units: mm
cols: 7
rows: 6
spacing: 60             # disk pitch
radius: 20              # disk radius
margin: 40              # face edge to the outer disk centres
orientationMarker: true # small dot on the left face between disks 0, 1, 7, 8
