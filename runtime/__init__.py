"""What every service process shares: Zenoh session options and opening, the router,
access control, site files, the start-up query to the plant and command-line plumbing.

Depends only on :mod:`schemas` (the wire contract); the services depend on it.
"""
