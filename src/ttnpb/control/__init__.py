"""The paper's clipped P-controller and the closed wiping loop."""
