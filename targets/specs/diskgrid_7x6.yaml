# A planar grid of 7x6 black disks, 40 mm pitch, 12 mm radius; a small dot between
# disks 0, 1, 7 and 8 fixes the orientation.
format: rigcal-target
version: 1
kind: diskgrid
name: diskgrid_7x6
cols: 7
rows: 6
spacing: 0.04
radius: 0.012
margin: 0.03
orientationMarker: true
