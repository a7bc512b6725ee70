"""Rendering and synthetic scenes with exact ground truth (the demo, the benchmarks, the tests), and
overlays of detections on images.
"""
