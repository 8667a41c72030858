"""Appearance-based place recognition: bag of visual words, Chow-Liu tree, FAB-MAP."""
