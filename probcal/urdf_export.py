"""Write a calibrated DH model back into a URDF: the chain's joint origins, nothing else.

Frames (SI; ``A2B`` = pose of A in B, as in :mod:`probcal.urdf`). The URDF chain
``base -> tip`` was converted to DH by :func:`probcal.urdf.urdf_chain`:
``T_base_tip(q) = base2dh T_0n(q) tip2last``. For moving joint k (DH joint k+1, turning
about or sliding along z of DH frame k), its child link frame at q = 0 sits in DH frame k
at the constant ``Y_k = (base2dh F_k)^-1 L_k`` (``F_k`` DH frame k at q = 0, ``L_k`` the
child link in the base link at q = 0, both nominal). ``Y_k`` puts the link's origin on the
joint's axis and maps the URDF ``<axis>`` to z, so the link can ride on the calibrated DH
frame k the same way: ``L_k(q) = G base2dh T_0k(q) M_{k+1}(q_{k+1}) W_k Y_k`` with the
calibrated ``T_0k`` (``M``: the joint's motion along z), where two freedoms that no
measurement of the chain can see are chosen to keep every link nearest its nominal
pose (least squares over the links' origins and axis tips at q = 0):
- ``W_k = Rz(phi_k) Tz(t_k)``, a turn about and a shift along the joint's own axis, which
  the joint's motion commutes with (where a link frame sits around its axis is a naming
  choice: DH frames of a nearly parallel pair swing far about it for a small tilt, as
  TIAGo's torso and arm_1 do);
- ``G``, a rigid motion of the whole chain on its base link, which the tracker frame
  absorbs (a tracker cannot see how the arm is mounted on the base).
Only the ``<origin>`` of the chain's moving joints changes (their ``<axis>``, limits and
everything else in the file stay as they are, fixed joints included). The calibrated
URDF's chain then satisfies ``T_base_tip(q) = base2dh' T_0n_calibrated(q) tip2last'`` for
every q, with ``base2dh' = G base2dh`` and ``tip2last'`` (:class:`CalibratedChain`); the
tracker sees the base link at ``base2tracker base2dh'^-1`` and a marker sits in the tip
link at ``tip2last'^-1 marker2last``. Links hanging off the chain move with the link they
hang from.
"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import unescape

import numpy as np
from scipy.optimize import least_squares

from probcal.errors import ProbcalError
from probcal.model import kinematics as kin
from probcal.model.arm import Arm
from probcal.spatial import invert_transform, make_transform, matrix_to_rpy, rot_z, so3_exp
from probcal.urdf import URDFChain, parse_joint, read_urdf_text


@dataclass(frozen=True, eq=False)
class CalibratedChain:
    """The new ``<origin>`` (4x4, parent link -> child link at q = 0) of every moving joint
    of the chain, by name; ``base2dh`` (DH frame 0 in the base link, the gauge chosen) and
    ``tip2last`` (the tip link in the calibrated DH frame n), so that the calibrated chain
    is ``T_base_tip(q) = base2dh T_0n(q) tip2last``."""

    origins: dict
    base2dh: np.ndarray
    tip2last: np.ndarray


#: length (m), about a link, that weighs a link frame's orientation against its origin in
#: the gauge fit (1 deg counts as 5 mm)
AXIS_LENGTH = 0.3
#: weight (per rad) of the ridge on the gauge's turns: it only picks one solution where
#: the fit has a null space (the turns are naming choices; TIAGo's need radians)
RIDGE = 1e-6
#: weight (per m) of the ridge on each link's shift along its own axis, against the
#: links' distances from nominal (m): on nearly parallel axes (a SCARA) sliding the chain
#: along them, the mounting one way and every link back, bought a millimetre of link
#: error for a metre of mounting (1.3 m measured); this keeps the shifts home
SHIFT_RIDGE = 0.1


def _turn_and_shift(phi: float, t: float) -> np.ndarray:
    """``Rz(phi) Tz(t)``."""
    return make_transform(rot_z(phi), [0.0, 0.0, t])


def _frame_points(T: np.ndarray) -> np.ndarray:
    """(k, 4, 3): each frame's origin and the tips of its axes ``AXIS_LENGTH`` long."""
    T = np.asarray(T)
    o = T[:, :3, 3]
    tips = o[:, None, :] + AXIS_LENGTH * np.swapaxes(T[:, :3, :3], 1, 2)
    return np.concatenate([o[:, None, :], tips], axis=1)


def _gauge(rides, y, link_nom) -> tuple[np.ndarray, np.ndarray]:
    """The base motion G and each link's ``W_k = Rz(phi_k) Tz(t_k)`` that bring the links
    ``G rides_k W_k y_k`` nearest ``link_nom`` (least squares over the frames' points;
    Levenberg-Marquardt from G = W = I). Returns (G, W (k, 4, 4))."""
    target = _frame_points(link_nom)
    n = len(rides)

    def links(x):
        G = make_transform(so3_exp(x[:3]), x[3:6])
        W = np.array([_turn_and_shift(x[6 + 2 * k], x[7 + 2 * k]) for k in range(n)])
        return G, W, G @ rides @ W @ y

    ridge = np.r_[np.full(6, RIDGE), np.tile([RIDGE, SHIFT_RIDGE], n)]

    def residuals(x):
        return np.concatenate([(_frame_points(links(x)[2]) - target).ravel(), ridge * x])

    x0 = np.zeros(6 + 2 * n)
    if np.abs(residuals(x0)).max() < 1e-12:          # already nominal
        return np.eye(4), np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    fit = least_squares(residuals, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    G, W, _ = links(fit.x)
    return G, W


def calibrated_chain(chain: URDFChain, arm: Arm) -> CalibratedChain:
    """Joint origins that make ``chain`` reproduce the calibrated ``arm`` (module docstring).

    ``arm`` must have the chain's moving joints, in order, with the same types and the
    same links (DH or Hayati) as ``chain.arm``; raises ProbcalError otherwise."""
    nominal = chain.arm
    if list(arm.joint_names) != list(nominal.joint_names):
        raise ProbcalError(chain.file, f"the arm's joints ({', '.join(arm.joint_names)}) are "
                                       f"not the chain's moving joints "
                                       f"({', '.join(nominal.joint_names)})")
    for a, b in zip(arm.joints, nominal.joints):
        if a.type != b.type or a.is_hayati != b.is_hayati:
            kind = lambda j: f"{j.type}{' Hayati' if j.is_hayati else ''}"   # noqa: E731
            raise ProbcalError(chain.file, f"joint {a.name!r} is {kind(a)} in the arm but "
                                           f"{kind(b)} in the URDF's DH model (convert with "
                                           f"the same --no-hayati choice)")
    f_nom = kin.frames(nominal, np.zeros(nominal.n))[0]
    f_cal = kin.frames(arm, np.zeros(arm.n))[0]
    link_nom = []                                    # child links of the moving joints, q = 0
    pose = np.eye(4)
    for joint in chain.joints:
        pose = pose @ joint.origin
        if joint.moving:
            link_nom.append(pose)
    link_nom = np.array(link_nom)
    rides = chain.base2dh @ f_cal[:-1]               # DH frame k: what link k rides on
    y = np.linalg.inv(chain.base2dh @ f_nom[:-1]) @ link_nom
    gauge, w = _gauge(rides, y, link_nom)
    link_cal = gauge @ rides @ w @ y
    origins, pose, k = {}, np.eye(4), 0
    for joint in chain.joints:
        if not joint.moving:
            pose = pose @ joint.origin
            continue
        link = link_cal[k]
        origins[joint.name] = invert_transform(pose) @ link
        pose, k = link, k + 1
    base2dh = gauge @ chain.base2dh
    return CalibratedChain(origins=origins, base2dh=base2dh,
                           tip2last=invert_transform(base2dh @ f_cal[-1]) @ pose)


def _fmt(values) -> str:
    return " ".join(repr(float(v) + 0.0) for v in values)


_COMMENT = re.compile(r"<!--.*?-->|<!\[CDATA\[.*?\]\]>", re.S)
_JOINT_TAG = re.compile(r"<joint\b([^>]*)>")
_ORIGIN_TAG = re.compile(r"<origin\b[^>]*>")
#: an origin whose calibrated transform is within this of the file's (m, and rotation
#: matrix entries) keeps its text
UNCHANGED = 1e-12


def _attribute(tag_attributes: str, name: str) -> str | None:
    m = re.search(rf"(?:^|\s){name}\s*=\s*(\"([^\"]*)\"|'([^']*)')", tag_attributes)
    if m is None:
        return None
    return unescape(m.group(2) if m.group(2) is not None else m.group(3),
                    {"&quot;": '"', "&apos;": "'"})


def _joint_span(blanked: str, name: str) -> tuple[int, int]:
    """Where the ``<joint name=name type=...>`` element (not a ``<transmission>``'s
    ``<joint name=...>``, which has no type) starts and ends in ``blanked``."""
    for m in _JOINT_TAG.finditer(blanked):
        attrs = m.group(1)
        if _attribute(attrs, "name") == name and _attribute(attrs, "type") is not None:
            end = m.end() if attrs.rstrip().endswith("/") else blanked.find("</joint>", m.end())
            return m.start(), (end if end >= 0 else len(blanked))
    raise ValueError(name)


def calibrated_urdf_text(urdf_text: str, origins: dict, file: str = "<urdf>") -> str:
    """The URDF XML ``urdf_text`` with the ``<origin>`` of the joints in ``origins`` (name
    -> 4x4, SI) rewritten where they changed. Only those tags' text changes: every other
    byte of the file (layout, comments, declaration, namespaces) stays as it was, so a
    nominal arm comes back byte for byte and a diff shows the calibration alone."""
    try:
        root = ET.fromstring(urdf_text.lstrip())
    except ET.ParseError as e:
        raise ProbcalError(file, f"not valid XML ({e})") from None
    joints = {el.get("name"): el for el in root.findall("joint")}
    missing = sorted(set(origins) - set(joints))
    if missing:
        raise ProbcalError(file, f"no joint {', '.join(missing)} in the URDF")
    blanked = _COMMENT.sub(lambda m: " " * len(m.group()), urdf_text)     # same offsets
    edits = []
    for name, T in origins.items():
        T = np.asarray(T, dtype=float)
        if np.abs(T - parse_joint(joints[name], file).origin).max() < UNCHANGED:
            continue                                  # as written: the text stays too
        tag = f'<origin xyz="{_fmt(T[:3, 3])}" rpy="{_fmt(matrix_to_rpy(T[:3, :3]))}"/>'
        start, end = _joint_span(blanked, name)
        m = _ORIGIN_TAG.search(blanked, start, end)
        if m is not None:
            stop = m.end()
            if not m.group().endswith("/>"):          # <origin ...></origin>
                close = blanked.find("</origin>", stop, end)
                stop = close + len("</origin>") if close >= 0 else stop
            edits.append((m.start(), stop, tag))
        else:                                         # no <origin>: before the first child
            first = blanked.find("<", blanked.index(">", start) + 1, end)
            line = urdf_text.rfind("\n", start, first) + 1
            indent = urdf_text[line:first] if urdf_text[line:first].isspace() else ""
            newline = "\r\n" if urdf_text[line - 2:line] == "\r\n" else "\n"
            edits.append((first, first, tag + (newline + indent if line > start else "")))
    out = urdf_text
    for a, b, text in sorted(edits, reverse=True):
        out = out[:a] + text + out[b:]
    return out


def write_calibrated_urdf(urdf_path, chain: URDFChain, arm: Arm, out) -> CalibratedChain:
    """Write the URDF at ``urdf_path`` with ``chain``'s joint origins calibrated to ``arm``
    to ``out`` (atomically); returns the :class:`CalibratedChain`."""
    from probcal.dataset import write_text_atomic

    urdf_path = Path(urdf_path)
    text, encoding = read_urdf_text(urdf_path)
    cal = calibrated_chain(chain, arm)
    write_text_atomic(out, calibrated_urdf_text(text, cal.origins, str(urdf_path)),
                      encoding=encoding)
    return cal
