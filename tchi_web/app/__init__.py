"""Layer 4: the viser browser app."""
