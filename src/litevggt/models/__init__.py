"""Model assemblies: the DINOv2 patch embedder, the alternating-attention aggregator and VGGT."""
