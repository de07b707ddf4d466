"""Euclidean reconstruction with a moving weakly calibrated rig (Devernay & Faugeras
1995, seed 001), one module per concept:

    upgrade        `upgrade`, the pipeline, and its result EuclideanUpgrade
    collineation   H12 between two projective reconstructions (DLT, LMedS, refinement)
    decomposition  Proposition 1, §3's D L decompositions (QL), Theorem 3 with Lemma 2,
                   the absolute conic shared by several rotations
    starts         candidate L and displacements from the decompositions
    solve          §5: least squares over L and the displacements (image or disparity space)
    bundle         maximum likelihood over L, the displacements and the points
    checks         observability and plausibility; DegenerateMotionError,
                   ImplausibleUpgradeError
    parameters     the 8 parameters of L, the 6 of a displacement, K of P L^-1

Two projective reconstructions of the same rigid scene, made with the rig's fixed
projective cameras from two positions, differ by a collineation H12 ~ L^-1 D12 L
(seed 001 eq. 1, 9): L (4, 4) takes the projective basis to a Euclidean frame, D12
is the rig's rigid displacement.
"""
