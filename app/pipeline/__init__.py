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
    compare    several lens models on the same views, one recommended and calibrated
               (pipeline.model_comparison; calib.model_comparison, rig.model_comparison)
    evaluate   held-out accuracy (pipeline.evaluation.evaluate, write_evaluation)
    report     the HTML report (pipeline.report.report; rigcal.app.report)
    export     a rig file -> mrcal, OpenCV, CamCal, Kalibr files (pipeline.export.export)

Reconstruction:

    match      image pairs or detection pairs -> matched pixels
               (pipeline.reconstruction.match_image_pairs, match_detection_pairs)
    triangulate  matched pixels -> points with covariance (triangulate_matches,
               write_points); dense clouds from rectified pairs (dense_pairs)
    weak-calibrate  matches -> F and the projective camera pair, the weak rig file
               (pipeline.weak.weak_calibrate, write_weak_rig, read_weak_rig)
    upgrade    a weak rig moved rigidly -> Euclidean points and cameras (Devernay &
               Faugeras; pipeline.weak.upgrade, write_upgrade)
    stratify   tracks and lines -> projective, affine, Euclidean (Faugeras et al.;
               recon.stratified.pipeline.stratify; files: pipeline.stratification)
"""
