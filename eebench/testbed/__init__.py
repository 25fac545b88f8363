"""A small trainable testbed: scripted-expert demos (``demos``), later training and building."""
