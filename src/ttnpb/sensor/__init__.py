"""The uSkin tactile sensor: taxel layout, moments, offset removal, and the XELA client (hardware)."""
