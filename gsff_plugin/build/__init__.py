"""The map build's stages, in the order they run: ``split`` (SplitGS-Loc's children), ``aggregate`` (composition
weights over the training views), ``select`` (anchor sampling of salient Gaussians), ``register`` (one descriptor
per selected Gaussian), ``refine_points`` (the map points moved to where their descriptors are found)."""
