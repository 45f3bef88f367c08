"""The scene model: meshes, cameras, poses, materials, lights."""
