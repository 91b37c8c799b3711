"""Cross-view person matching: single-view tracking, track features, geometry, clustering."""
