"""The committed model files (checkpoints and their model cards), shipped inside the package.

``models/`` at the repository root points here, so ``--weights models/sim-grasp.pt`` works from a
checkout, and :data:`stackgrasp.pipeline.models.MODELS_DIR` finds them in any install.
"""
