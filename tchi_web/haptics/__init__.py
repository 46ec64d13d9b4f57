"""Layer 2: haptic rendering on meshes, surfaces and tissue (trimesh and numpy)."""
