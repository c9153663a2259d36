"""Stage 2: G-ResNet oriented-anchor grasp detector and its parts."""
