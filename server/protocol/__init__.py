"""The contract shared with clients: key expressions, bus messages, scenario and map files.

Depends on nothing but the standard library, numpy and msgspec (the encoder).
"""
