"""Building blocks shared by the encoder, the aggregator and the heads."""
