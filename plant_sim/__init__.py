"""Simulated plants: the linear test plants, the water tank and the reactor.

Importing the package imports nothing else: :mod:`plant_sim.catalog` names every plant
and imports its module when it is first built.
"""
