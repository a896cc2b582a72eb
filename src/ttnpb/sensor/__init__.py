"""The uSkin tactile sensor's layout: taxel positions, moments and summaries of a force frame."""
