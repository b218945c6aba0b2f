"""Demonstrations: recording episodes (episodes, noise), planning and storing them (plan, shards,
manifest, dataset), and collecting them in parallel (collect)."""
