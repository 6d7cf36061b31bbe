"""Arms and helpers shared by the tests (random arms for the closed forms: CPA, JMM, lines to DH)."""
import numpy as np

from probcal.model.arm import Arm, Joint


def random_arm(n, rng, hayati=None, prismatic=None) -> Arm:
    joints = []
    for i in range(n):
        name = f"j{i + 1}"
        if i == hayati:
            joints.append(Joint(name, a=rng.uniform(0.2, 0.5), alpha=rng.uniform(-0.05, 0.05),
                                theta_offset=rng.uniform(-1, 1), beta=rng.uniform(-0.05, 0.05)))
        else:
            joints.append(Joint(name, type="prismatic" if i == prismatic else "revolute",
                                a=rng.uniform(-0.3, 0.3), d=rng.uniform(-0.3, 0.3),
                                alpha=rng.uniform(-2, 2), theta_offset=rng.uniform(-1, 1)))
    return Arm("random", tuple(joints))


def prism5() -> Arm:
    """An R-P-R-P-R-R arm with nearly normal axes 1 and 2 (an outside audit's case)."""
    P = dict(type="prismatic")
    deg = np.radians
    return Arm("prism5", (
        Joint("j1", a=0.050, d=0.400, alpha=deg(90.0)),
        Joint("j2", a=0.030, d=0.100, alpha=deg(-90.0), theta_offset=deg(90.0), **P),
        Joint("j3", a=0.250, d=0.020, alpha=deg(60.0), theta_offset=deg(10.0)),
        Joint("j4", a=0.0, d=0.050, alpha=deg(90.0), **P),
        Joint("j5", a=0.080, d=0.060, alpha=deg(-45.0)),
        Joint("j6", a=0.010, d=0.100, alpha=0.0)))


def marker_positions(arm, base2tracker, marker2last, q):
    """The marker's positions in the tracker's frame at readings q (N, n): the forward
    kinematics the predictions are differentiated against."""
    from probcal.model.kinematics import forward
    return (base2tracker @ forward(arm, q) @ marker2last)[:, :3, 3]
