"""Training entry points: the landmark network (`ultradp pretrain`)."""
