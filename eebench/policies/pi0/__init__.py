"""pi0 (lerobot's ``PI0Policy``): presets, local builds, checkpoints and the adapter."""
