"""Networks: encoder, decoders (N-DPC and baselines), generator, discriminator, classifier."""
