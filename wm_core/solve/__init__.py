"""Camera solve: feature tracks and bundle adjustment that refine the feed-forward cameras."""
