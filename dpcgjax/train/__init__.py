"""Training pipelines: shared loop machinery, encoder-decoder, GAN."""
