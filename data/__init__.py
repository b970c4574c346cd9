"""data: oracle demonstrations (generation, sharded store) and the five co-training tasks."""
