"""The contract shared with clients: ids, topics, key expressions, bus messages, the
Zenoh session configuration (as plain data), scenario and map files.

Depends on nothing but the standard library, numpy and msgspec (the encoder).
"""
