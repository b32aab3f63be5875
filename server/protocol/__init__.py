"""The contract shared with clients: scenario interchange format and (later) bus messages.

Depends on nothing but the standard library and numpy.
"""
