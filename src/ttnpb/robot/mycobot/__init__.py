"""The real myCobot 280 with the uSkin: typed hardware configuration, the safety watchdog, the XELA client
and the robot backend.

:mod:`~ttnpb.robot.mycobot.robot` drives the arm through pymycobot and :mod:`~ttnpb.robot.mycobot.xela`
reads the skin through the XELA server's WebSocket. Only the robot module imports pymycobot, when it
connects.
"""
