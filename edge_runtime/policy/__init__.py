"""Policies: observation in, a chunk of actions out."""
