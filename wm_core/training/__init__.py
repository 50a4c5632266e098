"""Training-time utilities (a differentiable Gaussian rasteriser in plain PyTorch: ``rasterizer``)."""
