"""Prediction heads: camera, dense DPT heads, Gaussian parameters."""
