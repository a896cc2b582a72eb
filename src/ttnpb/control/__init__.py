"""The paper's clipped P-controller, the safety layer and the closed wiping loop."""
