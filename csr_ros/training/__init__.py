"""Training of the CSR encoders (MoCo v2) and of the class-agnostic detector, on simulator training sets."""
