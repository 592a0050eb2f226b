"""Hazard perception: namer, detector, depth -> ellipsoid fit, optical-flow transport."""
