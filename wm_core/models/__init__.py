"""The WorldMirror network: image encoder, aggregator and the top-level model."""
