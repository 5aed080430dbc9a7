"""Multi-robot loop detection and closure: robots exchange compact latents over Zenoh (seed 7.5.2-7.5.3)."""
