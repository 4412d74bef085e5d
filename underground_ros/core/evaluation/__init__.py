"""The evaluation benchmark (paper Section IV, Table I), without ROS.

- :mod:`.methods`: method registry (paper names -> controller factory names) and suites.
- :mod:`.spec`: one episode's spec and its derived seed.
- :mod:`.runner`: flying specs in-process, in worker processes or on Ray.
- :mod:`.store`: the resumable JSON-lines record of a run.
- :mod:`.stats`: Wilson and bootstrap intervals; per-cell figures.
- :mod:`.tables`, :mod:`.plots`: the table (markdown, CSV, JSON) and pictures.
- :mod:`.paper`: the paper's Table I.
- :mod:`.consistency`: comparing in-process flights with flights through the node graph.
"""

from underground_ros.core.evaluation.methods import METHODS, PAPER_METHODS, SUITES, Method, Suite
from underground_ros.core.evaluation.spec import EpisodeSpec, RunSettings, episode_seed, plan_episodes

__all__ = ["METHODS", "PAPER_METHODS", "SUITES", "Method", "Suite", "EpisodeSpec", "RunSettings", "episode_seed",
           "plan_episodes"]
