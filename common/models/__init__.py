"""The model database (``database``: loading, native files, content hash) and the model builders
(planar, box, cylinder in ``builders``; structure from motion from photos in ``sfm``).
"""
