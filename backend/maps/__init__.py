"""Maps on disk: sessions, loop candidates and the versioned map folder format."""
