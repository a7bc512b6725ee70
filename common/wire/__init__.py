"""What crosses a process boundary: message schemas and their msgpack encoding (``messages``), topic
names (``topics``), access control (``access``) and rmw_zenoh's wire format (``rmw_zenoh``).
"""
