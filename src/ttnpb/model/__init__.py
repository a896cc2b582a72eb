"""TTNPB: the tactile transition network with parametric bias, its training and online recognition."""
