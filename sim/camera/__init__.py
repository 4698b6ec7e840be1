"""The camera: optics and sphere renderer, banded JPEG, the camera in the serve loop."""
