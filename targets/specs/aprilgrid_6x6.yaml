# Kalibr's default AprilGrid (kalibr wiki "Calibration targets"; EuRoC's target):
# 6x6 tag36h11 tags, 88 mm black squares, gaps of 0.3 * 88 mm = 26.4 mm.
# Kalibr's own aprilgrid.yaml (target_type: 'aprilgrid', same field names) loads as is.
format: rigcal-target
version: 1
kind: aprilgrid
name: aprilgrid_6x6
tagCols: 6
tagRows: 6
tagSize: 0.088          # edge of a tag's black square [m]
tagSpacing: 0.3         # gap between tags / tagSize
family: 36h11
borderBits: 2           # Kalibr prints 2-bit black borders (bit = tagSize / 10)
cornerSquares: true     # Kalibr's black squares at the tag corners
margin: 0.02            # white paper beyond the corner squares [m]
