"""rigcal.app: the application layer, on top of every library layer.

    rigcal.app.cli        the `rigcal` program: the command index and the dispatcher
    rigcal.app.commands   one module per job (`rigcal NAME`), each defining COMMANDS
    rigcal.app.session    the resumable lab session (`rigcal session`)
    rigcal.app.report     the HTML report of a calibration and its evaluation

Library modules (rigcal.targets, .calib, .rig, .recon) never import rigcal.app.
"""
