"""The pipeline: one function per stage, with typed inputs and outputs, that every front
end calls (the single commands `rigcal detect`, `rigcal rig`, ... and `rigcal session run`,
which adds only caching, manifests and scheduling: rigcal.app.session).

Calibration, in data-flow order (a stage's computation is the library's; the stage adds
the files it writes):

    detect     images -> one detection file per image, cached by image hash
               (pipeline.detect.detect; targets.detections)
    per-view   observations -> every camera calibrated alone at every position
               (rig.per_view.per_view_calibrations; pipeline.calibration.per_view runs
               its tasks where an Execution says)
    INITIAL    per-view calibrations -> the rig and the motion (rig.calibrate.initial_from_views)
    LM / SLM   INITIAL -> refined rig (rig.calibrate.refine_rig, disk bias included);
               ONE | per-view -> INITIAL -> LM/SLM at once: rig.calibrate.calibrate_rig;
               files: pipeline.calibration.write_calibration
    evaluate   held-out accuracy (pipeline.evaluation.evaluate, write_evaluation)
    report     the HTML report (pipeline.report.report; rigcal.app.report)
    export     a rig file -> mrcal, OpenCV, CamCal, Kalibr files (pipeline.export.export)

Reconstruction (pipeline.reconstruction): match -> triangulate (calibrated rig), or
weak-calibrate -> upgrade (Devernay & Faugeras), or stratify (Faugeras et al.).
"""
