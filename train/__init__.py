"""Training on curated shards: the student distilled, searched, pruned, evaluated, exported and benchmarked."""
