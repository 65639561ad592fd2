"""What the data say: identifiability, fit statistics, the gate, held-out tests, Cramer-Rao accuracy, the verdict."""
