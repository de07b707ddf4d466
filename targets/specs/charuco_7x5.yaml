# OpenCV's ChArUco board: 7 x 5 squares of 40 mm, 30 mm markers of DICT_5X5_100
# (as cv2.aruco.CharucoBoard_create(7, 5, 0.04, 0.03, DICT_5X5_100) draws it).
format: rigcal-target
version: 1
kind: charuco
units: mm
squares_x: 7
squares_y: 5
square_size: 40
marker_size: 30
dictionary: DICT_5X5_100
margin: 10
name: charuco_7x5
