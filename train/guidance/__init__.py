"""Score distillation guidance: SD 1.5 + ControlNet openpose, and offline stand-ins."""
