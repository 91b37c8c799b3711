"""Synthetic scenes with ground truth: cameras (``rig``), people (``people``), detector output
(``observe``) and re-ID-like features (``appearance``); the stage is ``synthesize``."""
