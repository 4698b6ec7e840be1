"""Vision: frame sources, JPEG decoding and the red-sphere detector."""
