"""Data: track files, scene windows, ETH/UCY, SDD, user files and the synthetic crowd."""
