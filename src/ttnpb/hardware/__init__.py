"""The real arm and skin: typed hardware configuration and the safety watchdog.

The drivers themselves live beside their simulated counterparts: :mod:`ttnpb.robot.mycobot` (myCobot 280
through pymycobot) and :mod:`ttnpb.sensor.xela` (uSkin through the XELA server's WebSocket). Nothing here
imports pymycobot; only :mod:`ttnpb.robot.mycobot` does, when it connects.
"""
