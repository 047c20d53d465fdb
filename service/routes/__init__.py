"""HTTP routes: health, REST v1 and the Open Inference Protocol v2."""
