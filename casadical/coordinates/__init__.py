"""The Adjoint-error coordinates: the calibration Jacobian, step bases and updates, and each method's model set."""
