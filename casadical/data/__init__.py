"""Measurements: rows, targets, frames and their registration, sampling, noise, the paper's metric."""
