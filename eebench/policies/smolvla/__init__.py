"""SmolVLA (lerobot's ``SmolVLAPolicy``): presets, local builds, checkpoints and the adapter."""
