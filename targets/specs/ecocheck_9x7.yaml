# BoofCV's ECoCheck board: 9 x 7 squares of 30 mm (BoofCV's "7x9n1", error correction 3);
# the outer squares are half as wide, as BoofCV prints them.
format: rigcal-target
version: 1
kind: ecocheck
units: mm
squares_x: 9
squares_y: 7
square_size: 30
name: ecocheck_9x7
