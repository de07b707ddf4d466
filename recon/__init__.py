"""rigcal.recon: reconstruction with calibrated or weakly calibrated rigs."""
