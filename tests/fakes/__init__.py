"""Fakes that speak the real wire protocols on loopback, so the real client code runs in the tests:
a XELA server on 127.0.0.1 (:mod:`fakes.xela_server`) and a myCobot 280 on a pseudo-terminal
(:mod:`fakes.mycobot`)."""
