"""Pure control math for the RoboShip arm: model, tank geometry, control law.

Imports numpy and pinocchio only; starts no threads and does no I/O beyond
reading its model files.
"""
