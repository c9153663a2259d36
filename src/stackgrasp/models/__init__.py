"""Neural networks: the stage-2 grasp detector (G-ResNet) and, later, the stage-1 detector."""
