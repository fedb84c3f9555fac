"""Morphogene-space construction: the RAE's structural targets (topology classes, tree-edit distances) [13]."""
