"""Die design: springback of the rod (springback.py), the compensated die curve (curve.py) and
the checked die pair (blocks.py). Runs only when the study has a ``[die]`` table."""
