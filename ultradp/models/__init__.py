"""Neural networks: the ResNet-18-topology image trunk and the landmark network."""
