"""rigcal.recon: reconstruction with calibrated or weakly calibrated rigs.

Calibrated rigs (issue 9):
    triangulate      points + 3x3 covariance + status from matched pixels of N cameras
    rectify          rectified pinhole pair and remap tables for any registered model
    latlon           latitude–longitude rectified pair for wide and fisheye lenses
    dense            SGBM disparity -> depth -> point cloud (rig frame, metres)
    matching         SIFT/ORB + ratio test + the rig's epipolar check; target ids
    ply, vnl         PLY clouds; `# camera point x y` / `# point X Y Z sx sy sz status`
    rig_input        rigcal-rig file, mrcal .cameramodel files or BoofCV stereo.yaml
    synthetic_scene  textured planes / boxes through any model, with per-pixel truth
    bench_recon      accuracy tables (synthetic truth; BoofCV Bumblebee2 scenes)
"""
