"""rigcal.recon.stratified: stratified reconstruction (Faugeras et al. 1995, seed 000).

    projective   §2: N-view projective structure (5-point bases, LMedS with
                 bucketing and eq. 6 draws, blocks glued, refined, outliers marked)
    glue         §2.4.2: the collineation between the bases of consecutive blocks
    refinement   §2.5: projective bundle adjustment or epipolar line adjustment
    upgrade      §3: points at infinity (joint and per-image), plane at infinity,
                 H_a, Euclidean upgrade from orthogonal lines or anchors, scale
    pipeline     stratify(): everything, end to end
    evaluate     angles, parallelism, 3-D error after similarity alignment
    synthetic    box buildings with a gable roof, noisy tracks with outliers, segments
    io, cli      vnl tables, PLY/OBJ, plots; `rigcal stratify`
"""
from rigcal.recon.stratified.pipeline import (SceneConstraints, StratifiedReconstruction,
                                              stratify)
from rigcal.recon.stratified.projective import (ProjectiveOptions, ProjectiveStructure,
                                                draw_count, projective_structure)
from rigcal.recon.stratified.upgrade import ImageLines

__all__ = ["ImageLines", "ProjectiveOptions", "ProjectiveStructure", "SceneConstraints",
           "StratifiedReconstruction", "draw_count", "projective_structure", "stratify"]
