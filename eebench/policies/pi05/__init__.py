"""pi0.5 (lerobot's ``PI05Policy``): presets, local builds, checkpoints and the adapter."""
