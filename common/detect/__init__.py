"""The seven MOPED steps as pure functions over numpy arrays and small dataclasses, their composition
(``pipeline``), the scheduler, configuration (the paper's defaults), camera and geometry. No zenoh,
msgpack or mcap here.
"""
