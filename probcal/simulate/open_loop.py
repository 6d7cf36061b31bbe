"""Open-loop experiment: a tracker measures markers on the last link at random poses.

Configurations are uniform over the joint limits shrunk by 10 % (the central 90 % of
each range); each pose gets one joint-sensor reading, shared by its markers' rows. With a
joint ``deflection`` (probcal.model.deflection) the links sit at the deflected angles of
the true configuration while the joint sensors read the configuration itself.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from probcal.model.arm import Arm
from probcal.simulate.configurations import random_configurations
from probcal.simulate.tracking import marker_table


def simulate_open_loop(arm: Arm, limits, base2tracker, markers: dict, tracker, joints,
                       rng: np.random.Generator, poses: int = 250, orientation: bool = False,
                       tracker_name: str = "tracker", shrink: float = 0.1,
                       deflection=None, configurations=None) -> pd.DataFrame:
    """The ``poses.csv`` table (SI) of ``poses`` random poses of the true ``arm``, or of
    the (N, n) true ``configurations`` when given (``poses`` is then ignored).

    ``limits`` (n, 2) are the nominal joint limits; ``markers`` maps name -> marker2last;
    ``tracker`` and ``joints`` are :mod:`probcal.sensors` models.
    """
    q_true = random_configurations(limits, poses, rng, shrink) if configurations is None \
        else np.asarray(configurations, dtype=float)
    readings = joints.measure(q_true, rng)
    q_link = q_true if deflection is None else deflection.link_angles(arm, q_true)
    return marker_table(arm, q_link, readings, base2tracker, markers, tracker, rng,
                        orientation, tracker_name)
