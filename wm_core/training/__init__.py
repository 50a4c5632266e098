"""Training: the dataset layout and sampler (``data``), the losses, the training loop (``train``);
views are rendered by ``wm_core.render``."""
