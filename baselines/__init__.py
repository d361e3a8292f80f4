"""RL baselines and classical controllers, scored with the same code as the DMPC."""
