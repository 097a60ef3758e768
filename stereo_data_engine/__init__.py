"""Curation: in-the-wild stereo video in, pseudo-labelled WebDataset shards and per-frame statistics out."""
