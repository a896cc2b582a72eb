"""The digital twin: the simulator served over the real wire protocols, so the hardware drivers run
unchanged against it (``ttnpb hw twin``, docs/hardware.md).

- :mod:`ttnpb.twin.xela_server`: a XELA-compatible WebSocket server on 127.0.0.1 (welcome message, then
  frames in the 1.7.6 hex or 1.7.7 integer-list encoding at the device's rate);
- :mod:`ttnpb.twin.mycobot_serial`: a myCobot 280 on a pseudo-terminal that answers pymycobot's frames;
- :mod:`ttnpb.twin.physics`: the MuJoCo arm and skin stepped in real time, its servos driven by the
  joint targets arriving over the serial link;
- :mod:`ttnpb.twin.faults`: the faults a user can inject (latency, dropped frames, a stalled serial
  reply, an unplugged sensor);
- :mod:`ttnpb.twin.rig`: :class:`DigitalTwin`, the three coupled, and the ``hw.yaml`` pointing at them.
"""
