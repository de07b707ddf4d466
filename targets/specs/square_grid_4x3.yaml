# BoofCV's square grid (its Sony_DSC-HX5V_Square sample): 4 rows x 3 columns of 30 mm black
# squares, 30 mm of white between neighbouring squares.
format: rigcal-target
version: 1
kind: square_grid
units: mm
rows: 4
cols: 3
square_size: 30
spacing: 30
margin: 20
name: square_grid_4x3
