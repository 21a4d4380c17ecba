"""Refinement at test time: per sample (the paper) and on the whole test split (the authors' code)."""
