"""Calibration-target specs: one YAML file per target, read alike by detector, solver,
renderer and printer; the built-in ones (*.yaml) live in this folder.

Modules:
  base          what every spec gives (TargetSpec: points, ids, circles, surfaces, front
                normal), Circles, Surface and the drawing helpers of the kinds
  fields        the YAML fields of a kind: Field, parsers and the limits they enforce
  aprilgrid, chessboard, charuco, disk_grids, camcal_setup
                the kinds, each in the frame of the peer whose files it reads (the
                module's docstring gives frame and numbering); camcal_setup also reads
                and writes CamCal's setup files
  loader        the kind registry (SPEC_KINDS) and the YAML reader and writer:
                load_spec, resolve_spec (a file or a built-in name), format_spec

Lengths are metres unless the YAML says `units: mm` (or cm); converted when read.
`units: square` gives a board of unknown physical size in squares (TargetSpec.length_unit).
"""
