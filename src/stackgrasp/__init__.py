"""stackgrasp: two-stage grasp detection for clearing stacked piles.

Stage 1 (R-YOLOv3) finds unoccluded top-layer objects as rotated boxes; stage 2
(G-ResNet, oriented anchors) predicts a parallel-jaw grasp on the chosen object.
Conventions (pixels, degrees CCW on screen, metres) are in ``DESIGN.md`` section 2.
"""

__version__ = "0.1.0"
