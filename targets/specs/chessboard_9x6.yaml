# OpenCV-style chessboard: 9x6 inner corners, 30 mm squares (the top-left square is black).
format: rigcal-target
version: 1
kind: chessboard
name: chessboard_9x6
cols: 9                 # inner corners per row
rows: 6                 # inner corners per column
squareSize: 0.03
margin: 0.03
