"""Read a robot's kinematic chain from a URDF file and turn it into a DH model.

URDF semantics (ROS ``urdf`` spec), used by :func:`urdf_forward`:
- a joint's ``<origin xyz rpy>`` is the pose of its child link frame in its parent link
  frame at q = 0 (rpy: ``R = Rz(y) Ry(p) Rx(r)``);
- the joint then rotates the child about (revolute, continuous) or translates it along
  (prismatic) its unit ``<axis>`` (default ``1 0 0``), expressed in the child frame:
  ``T_parent_child(q) = origin @ Rot(axis, q)`` or ``origin @ Trans(q axis)``;
- fixed joints have no motion; mimic couplings are not modelled (each joint is its own).

:func:`urdf_chain` walks the chain from a base link to a tip link, takes each moving
joint's axis at q = 0 as a line in the base link's frame and converts the lines to a DH
model with :func:`probcal.model.lines.lines_to_arm`. The result satisfies, for every q,
``T_base_tip(q) = base2dh @ T_0n(q) @ tip2last`` (``A2B`` = pose of A in B). Only
``xml.etree`` is used; lengths are metres, angles radians.
"""
from __future__ import annotations

import re

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from probcal.errors import ProbcalError
from probcal.model.arm import Arm, Joint
from probcal.model.kinematics import forward
from probcal.spatial import invert_transform, make_transform, rpy_to_matrix, so3_exp
from probcal.units import SI, Units

MOVING_TYPES = ("revolute", "continuous", "prismatic")
KNOWN_TYPES = MOVING_TYPES + ("fixed", "planar", "floating")
#: m: a joint origin farther than this from its parent link is not a robot's (a wrong unit)
MAX_OFFSET = 1000.0
#: m: a chain joint's origin farther than this from its parent link gets a note (mm?)
FAR_OFFSET = 10.0


@dataclass(frozen=True, eq=False)
class URDFJoint:
    """One ``<joint>`` of a URDF (SI).

    ``origin`` is the 4x4 pose of the child link frame in the parent link frame at q = 0;
    ``axis`` the unit motion axis in the child frame (zeros for a fixed joint);
    ``limits`` ``(lower, upper)`` in rad or m, None for fixed and continuous joints or
    when the URDF gives none or lower == upper (an absent bound is 0, as in the URDF spec;
    lower > upper is an error); ``mimic`` the name of the joint it mimics, if any.
    """

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    limits: tuple[float, float] | None = None
    mimic: str | None = None

    @property
    def moving(self) -> bool:
        return self.type in MOVING_TYPES


@dataclass(frozen=True, eq=False)
class URDFModel:
    """The links and joints of a URDF file (only the tree; no inertia or geometry)."""

    name: str
    links: tuple[str, ...]
    joints: tuple[URDFJoint, ...]
    file: str = "<urdf>"

    @property
    def root(self) -> str:
        """The link that is no joint's child (the first one in file order)."""
        children = {j.child for j in self.joints}
        root = next((link for link in self.links if link not in children), None)
        if root is None:
            raise ProbcalError(self.file, _loop_message(self.joints))
        return root

    def root_of(self, link: str) -> str:
        """The root link above ``link`` (``link`` itself if it is a root; :attr:`root`
        for an unknown link, which :meth:`chain` then names). With several root links
        (an orphan link, two robots in one file) this is the one whose tree holds it."""
        if link not in self.links:
            return self.root
        parent = {j.child: j.parent for j in self.joints}
        seen = set()
        while link in parent and link not in seen:
            seen.add(link)
            link = parent[link]
        return link

    def chain(self, base: str, tip: str) -> tuple[URDFJoint, ...]:
        """The joints from link ``base`` down to link ``tip``, base to tip (fixed included).

        Raises ProbcalError (naming the file) for an unknown link, base == tip, a tip
        that does not descend from base, a loop of joints, or a planar/floating joint on
        the way.
        """
        for role, link in (("base", base), ("tip", tip)):
            if link not in self.links:
                raise ProbcalError(self.file, f"unknown {role} link {link!r} "
                                   f"(links: {_short_list(self.links)})")
        if base == tip:
            raise ProbcalError(self.file, f"base and tip are the same link {base!r}")
        parent_joint = {j.child: j for j in self.joints}
        path, link = [], tip
        while link != base:
            joint = parent_joint.get(link)
            if len(path) > len(self.joints):        # walked round a loop of joints
                raise ProbcalError(self.file, _loop_message(self.joints))
            if joint is None:
                above = _ancestors(parent_joint, base)
                hint = (f"; {tip!r} is above {base!r} (swap --base and --tip)"
                        if tip in above else "")
                raise ProbcalError(self.file, f"no chain from {base!r} to {tip!r}: {tip!r} "
                                   f"does not descend from {base!r}{hint}")
            path.append(joint)
            link = joint.parent
        path.reverse()
        for j in path:
            if not (j.moving or j.type == "fixed"):
                raise ProbcalError(self.file, f"joint {j.name!r} on the chain {base!r} -> "
                                   f"{tip!r} is {j.type}; only revolute, continuous, "
                                   f"prismatic and fixed joints can be calibrated")
        return tuple(path)


@dataclass(frozen=True, eq=False)
class URDFChain:
    """A URDF chain from ``base`` to ``tip`` and its DH model.

    ``T_base_tip(q) = base2dh @ forward(arm, q) @ tip2last`` for every q (the arm's joints
    are the chain's moving joints, base to tip, named as in the URDF).
    ``base2dh``: pose of DH frame 0 in the base link; ``tip2last``: pose of the tip link
    in DH frame n. ``joints`` are all URDF joints of the chain (fixed ones included).
    """

    arm: Arm
    base2dh: np.ndarray
    tip2last: np.ndarray
    base: str
    tip: str
    joints: tuple[URDFJoint, ...]
    file: str = "<urdf>"
    notes: tuple[str, ...] = field(default=())

    @property
    def moving_joints(self) -> tuple[URDFJoint, ...]:
        return tuple(j for j in self.joints if j.moving)


# --- parsing ---------------------------------------------------------------------------
_DECLARED_ENCODING = re.compile(rb"""^\s*<\?xml[^>]*\bencoding\s*=\s*["']([A-Za-z0-9._-]+)["']""")


def read_urdf_text(path) -> tuple[str, str]:
    """A URDF file's text and encoding: the one its XML declaration names, else UTF-8
    (a byte-order mark allowed: then 'utf-8-sig', which writes it back). Raises ProbcalError naming the file if it cannot be read
    or decoded."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ProbcalError(path, f"cannot read the URDF ({e.strerror or e})") from None
    m = _DECLARED_ENCODING.match(data[:400])
    encoding = m.group(1).decode("ascii") if m else "utf-8"
    utf8 = encoding.lower().replace("_", "-") == "utf-8"
    try:
        text = data.decode("utf-8-sig" if utf8 else encoding)
    except LookupError:
        raise ProbcalError(path, f"the XML declaration names an unknown encoding "
                                 f"{encoding!r}") from None
    except UnicodeDecodeError as e:
        raise ProbcalError(path, f"not {encoding} text: byte {e.start} cannot be decoded "
                                 f"({e.reason}); declare the file's encoding in its "
                                 f"<?xml ...?> line") from None
    if utf8 and data.startswith(b"\xef\xbb\xbf"):
        encoding = "utf-8-sig"                      # written back with its byte-order mark
    return text, encoding


def read_urdf(path) -> URDFModel:
    """Parse a URDF file; raises ProbcalError naming the file for anything malformed."""
    text, _ = read_urdf_text(path)
    return parse_urdf(text, file=str(path))


def parse_urdf(text: str, file: str = "<urdf>") -> URDFModel:
    """Parse URDF XML text. ``file`` names the source in error messages."""
    try:
        root = ET.fromstring(text.lstrip())     # blanks before <?xml ...?> are common
    except ET.ParseError as e:
        raise ProbcalError(file, f"not valid XML ({e}){_xacro_hint(text)}") from None
    _check_expanded(root, file)
    if root.tag != "robot":
        raise ProbcalError(file, f"the root element is <{root.tag}>, expected <robot>")
    links = []
    for el in root.findall("link"):
        name = el.get("name")
        if not name:
            raise ProbcalError(file, "a <link> has no name")
        if name in links:
            raise ProbcalError(file, f"link {name!r} is defined twice")
        links.append(name)
    if not links:
        raise ProbcalError(file, "the URDF has no <link>")
    joints, seen, child_of = [], set(), {}
    for el in root.findall("joint"):       # direct children only: not <transmission> ones
        j = parse_joint(el, file)
        if j.name in seen:
            raise ProbcalError(file, f"joint {j.name!r} is defined twice")
        seen.add(j.name)
        for role, link in (("parent", j.parent), ("child", j.child)):
            if link not in links:
                raise ProbcalError(file, f"joint {j.name!r}: {role} link {link!r} is not "
                                   f"defined")
        if j.child in child_of:
            raise ProbcalError(file, f"link {j.child!r} is the child of two joints "
                               f"({child_of[j.child]!r} and {j.name!r})")
        child_of[j.child] = j.name
        joints.append(j)
    if _find_loop(joints):
        raise ProbcalError(file, _loop_message(joints))
    return URDFModel(name=root.get("name") or "robot", links=tuple(links),
                     joints=tuple(joints), file=file)


#: xacro elements a plain URDF may keep (they define nothing the robot needs)
XACRO_HARMLESS = ("property", "arg")


def _xacro_hint(text: str) -> str:
    return "; is it xacro? run xacro first" if "xacro" in text else ""


def _check_expanded(root, file) -> None:
    """A ProbcalError for xacro left in the file: a ``${...}`` expression in an
    attribute, or a xacro element that would add links and joints (``include``, a macro
    call): probcal reads plain URDF."""
    for el in root.iter():
        tag = el.tag if isinstance(el.tag, str) else ""
        if tag.startswith("{") and "xacro" in tag.split("}")[0]:
            local = tag.split("}", 1)[1]
            if local not in XACRO_HARMLESS:
                raise ProbcalError(file, f"unexpanded xacro element <xacro:{local}>: run "
                                         f"xacro first (probcal reads plain URDF)")
        for key, value in el.attrib.items():
            if "${" in value or "$(" in value:
                local = tag.split("}", 1)[-1]
                raise ProbcalError(file, f"unexpanded xacro expression in <{local} "
                                         f"{key}={value!r}>: run xacro first (probcal reads "
                                         f"plain URDF)")


def _find_loop(joints) -> list[URDFJoint] | None:
    """The joints of a loop (each one's parent the next one's child, from the first one in
    ``joints``' order), or None for a forest.

    Walks up from every link (each link has at most one parent joint), so every loop,
    not only one without a root link, is found; O(number of joints)."""
    order = {id(j): k for k, j in enumerate(joints)}
    parent_joint = {j.child: j for j in joints}
    done = set()                               # links known to lead up to a root
    for start in parent_joint:
        path, on_path, link = [], set(), start
        while link in parent_joint and link not in done and link not in on_path:
            on_path.add(link)
            path.append(parent_joint[link])
            link = path[-1].parent
        if link in on_path:
            loop = path[next(k for k, j in enumerate(path) if j.child == link):][::-1]
            first = min(range(len(loop)), key=lambda k: order[id(loop[k])])
            return loop[first:] + loop[:first]
        done |= on_path
    return None


def _loop_message(joints) -> str:
    loop = _find_loop(joints) or []
    steps = "".join(f" -[{j.name}]-> {j.child}" for j in loop)
    where = f": {loop[0].parent}{steps}" if loop else ""
    return f"the joints form a loop{where} (a URDF must be a tree)"


def parse_joint(el, file) -> URDFJoint:
    """A ``<joint>`` element (ElementTree) as a :class:`URDFJoint`; ProbcalError naming
    ``file`` if malformed."""
    name = el.get("name")
    if not name:
        raise ProbcalError(file, "a <joint> has no name")
    jtype = el.get("type")
    if jtype not in KNOWN_TYPES:
        raise ProbcalError(file, f"joint {name!r}: unknown type {jtype!r} "
                           f"(URDF types: {', '.join(KNOWN_TYPES)})")
    links = {}
    for role in ("parent", "child"):
        sub = el.find(role)
        if sub is None or not sub.get("link"):
            raise ProbcalError(file, f"joint {name!r}: missing <{role} link=...>")
        links[role] = sub.get("link")
    org = el.find("origin")
    xyz = _numbers(org, "xyz", 3, (0.0, 0.0, 0.0), name, file)
    if np.abs(xyz).max() > MAX_OFFSET:
        raise ProbcalError(file, f"joint {name!r}: <origin xyz> {' '.join(f'{v:g}' for v in xyz)} "
                                 f"m is beyond {MAX_OFFSET:g} m from its parent link: not a "
                                 f"robot's geometry (URDF lengths are in metres)")
    rpy = _numbers(org, "rpy", 3, (0.0, 0.0, 0.0), name, file)
    origin = make_transform(rpy_to_matrix(rpy), xyz)
    axis = np.zeros(3)
    limits = None
    if jtype in MOVING_TYPES:
        axis = _numbers(el.find("axis"), "xyz", 3, (1.0, 0.0, 0.0), name, file)
        norm = np.linalg.norm(axis)
        if norm < 1e-12:
            raise ProbcalError(file, f"joint {name!r}: {jtype} joint with a zero axis")
        axis = axis / norm
        lim = el.find("limit")
        if jtype != "continuous" and lim is not None:
            lo = _numbers(lim, "lower", 1, (0.0,), name, file)[0]
            hi = _numbers(lim, "upper", 1, (0.0,), name, file)[0]
            if lo > hi:
                absent = None in (lim.get("lower"), lim.get("upper"))
                raise ProbcalError(file, f"joint {name!r}: <limit lower={lim.get('lower')!r} "
                                   f"upper={lim.get('upper')!r}> has lower > upper"
                                   f"{' (an absent bound is 0)' if absent else ''}")
            if lo < hi:
                limits = (float(lo), float(hi))
    mimic_el = el.find("mimic")
    mimic = mimic_el.get("joint") if mimic_el is not None else None
    return URDFJoint(name=name, type=jtype, parent=links["parent"], child=links["child"],
                     origin=origin, axis=axis, limits=limits, mimic=mimic)


def _numbers(el, attr, count, default, joint, file) -> np.ndarray:
    """``count`` floats from an attribute, or ``default`` when the element/attribute is absent."""
    raw = None if el is None else el.get(attr)
    if raw is None:
        return np.array(default, dtype=float)
    parts = raw.split()
    try:
        vals = np.array([float(p) for p in parts], dtype=float)
    except ValueError:
        vals = None
    if vals is None or vals.shape != (count,) or not np.all(np.isfinite(vals)):
        what = f"{count} numbers" if count > 1 else "a number"
        raise ProbcalError(file, f"joint {joint!r}: <{el.tag} {attr}={raw!r}> is not {what}")
    return vals


def _ancestors(parent_joint, link) -> list[str]:
    out = []
    while link in parent_joint and len(out) <= len(parent_joint):   # bounded: loops
        link = parent_joint[link].parent
        out.append(link)
    return out


def _short_list(names, k=8) -> str:
    names = list(names)
    head = ", ".join(names[:k])
    return head + (f", ... ({len(names)} in all)" if len(names) > k else "")


# --- forward kinematics of the URDF itself ---------------------------------------------
def _motion(joint: URDFJoint, q: np.ndarray) -> np.ndarray:
    """(N, 4, 4) motion of a moving joint in its child frame for readings q (N,)."""
    if joint.type == "prismatic":
        return make_transform(np.broadcast_to(np.eye(3), (len(q), 3, 3)),
                              q[:, None] * joint.axis)
    return make_transform(so3_exp(q[:, None] * joint.axis), np.zeros((len(q), 3)))


def chain_forward(joints, q, file="<urdf>") -> np.ndarray:
    """Pose of the last child link in the first parent link, (N, 4, 4), per URDF semantics.

    ``q`` is (N, m) or (m,) readings of the moving joints among ``joints``, in order.
    """
    moving = [j for j in joints if j.moving]
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != len(moving):
        raise ProbcalError(file, f"q must be (N, {len(moving)}) for the moving joints "
                           f"{[j.name for j in moving]}, got shape {q.shape}")
    T = np.broadcast_to(np.eye(4), (q.shape[0], 4, 4)).copy()
    k = 0
    for j in joints:
        T = T @ j.origin
        if j.moving:
            T = T @ _motion(j, q[:, k])
            k += 1
    return T


def urdf_forward(chain_or_urdf, q, base: str | None = None, tip: str | None = None):
    """Independent FK ``T_base_tip(q)`` (N, 4, 4) of a URDF chain (plain URDF semantics).

    ``chain_or_urdf``: a :class:`URDFChain` (its base and tip), or a :class:`URDFModel` /
    path to a URDF file together with ``base`` and ``tip``. ``q``: (N, m) readings of the
    chain's moving joints, base to tip (rad or m).
    """
    if isinstance(chain_or_urdf, URDFChain):
        return chain_forward(chain_or_urdf.joints, q, chain_or_urdf.file)
    model = chain_or_urdf if isinstance(chain_or_urdf, URDFModel) else read_urdf(chain_or_urdf)
    if base is None or tip is None:
        raise ProbcalError(model.file, "urdf_forward needs base and tip links")
    return chain_forward(model.chain(base, tip), q, model.file)


def zero_axes(joints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Moving joints' axes at q = 0 in the first parent link's frame.

    Returns (directions (m, 3), points (m, 3), T_base_tip at q = 0 (4, 4)); a joint's
    point is the origin of its child frame (on the axis).
    """
    T = np.eye(4)
    dirs, points = [], []
    for j in joints:
        T = T @ j.origin
        if j.moving:
            dirs.append(T[:3, :3] @ j.axis)
            points.append(T[:3, 3].copy())
    return np.array(dirs).reshape(-1, 3), np.array(points).reshape(-1, 3), T


# --- conversion to DH ------------------------------------------------------------------
def urdf_chain(urdf, base: str, tip: str, *, units: Units = SI, name: str | None = None,
               hayati: bool = True, tidy: float = 1e-10, check_seed: int = 0) -> URDFChain:
    """The DH model of the URDF chain ``base`` -> ``tip`` (see the module docstring).

    ``urdf``: a path or a :class:`URDFModel`. ``units``: the units the arm is written in
    (values stay SI). ``hayati``: use Hayati links for consecutive (nearly) parallel
    revolute axes (within 2 deg; lines_to_arm's ``hayati='auto'``), else plain DH.
    ``tidy``: DH parameters smaller than this (m or rad) are set to 0 (``tip2last`` is
    computed afterwards, so the identity above stays exact).
    The moving joints' zero-configuration axes are the lines; the tip link's pose at
    q = 0 is the last-frame hint, so DH frame n sits on the tip link where it can.
    The result is checked against :func:`urdf_forward` at a few seeded random
    configurations (a failure is a bug, reported as ProbcalError).
    """
    from probcal.model.lines import Line, lines_to_arm

    model = urdf if isinstance(urdf, URDFModel) else read_urdf(urdf)
    joints = model.chain(base, tip)
    moving = [j for j in joints if j.moving]
    if not moving:
        raise ProbcalError(model.file, f"the chain {base!r} -> {tip!r} has no moving joint")
    notes = []
    far = {j.name: float(np.linalg.norm(j.origin[:3, 3])) for j in joints}
    far = {name: r for name, r in far.items() if r > FAR_OFFSET}
    if far:
        worst = max(far, key=far.get)
        notes.append(f"{len(far)} joint origin(s) of the chain lie beyond {FAR_OFFSET:g} m "
                     f"from their parent link ({worst!r}: {far[worst]:.4g} m); URDF lengths "
                     f"are metres: is the file in mm?")
    for j in moving:
        if j.mimic:
            notes.append(f"joint {j.name!r} mimics {j.mimic!r} in the URDF; probcal treats "
                         f"it as an independent joint")
    dirs, points, base2tip0 = zero_axes(joints)
    lines = [Line(d, p) for d, p in zip(dirs, points)]
    jtypes = ["prismatic" if j.type == "prismatic" else "revolute" for j in moving]
    try:
        res = lines_to_arm(lines, np.zeros(len(moving)), jtypes, [j.name for j in moving],
                           last2world=base2tip0, hayati="auto" if hayati else False)
    except ValueError as e:
        raise ProbcalError(model.file, f"cannot convert {base!r} -> {tip!r} to DH: {e}") \
            from None
    arm = res.arm
    if tidy > 0:                       # rounding noise such as 1e-17 m or 1e-14 rad -> 0
        p = arm.params
        arm = arm.with_params(np.where(np.abs(p) < tidy, 0.0, p))
    limits = [j.limits for j in moving]
    arm = Arm(name=name or model.name, units=units,
              joints=tuple(_with_limits(jt, lim) for jt, lim in zip(arm.joints, limits)))
    base2dh = np.asarray(res.base2world, dtype=float)
    tip2last = invert_transform(base2dh @ forward(arm, np.zeros(arm.n))[0]) @ base2tip0
    chain = URDFChain(arm=arm, base2dh=base2dh, tip2last=tip2last, base=base, tip=tip,
                      joints=joints, file=model.file, notes=tuple(notes))
    _check(chain, check_seed)
    return chain


def _with_limits(joint: Joint, limits) -> Joint:
    return replace(joint, limits=limits)


def _check(chain: URDFChain, seed: int, count: int = 8, tol: float = 1e-8) -> None:
    rng = np.random.default_rng(seed)
    lim = chain.arm.limits()
    q = rng.uniform(lim[:, 0], lim[:, 1], size=(count, chain.arm.n))
    err = np.abs(chain.base2dh @ forward(chain.arm, q) @ chain.tip2last
                 - urdf_forward(chain, q)).max()
    if err > tol:
        raise ProbcalError(chain.file, f"internal error: the DH model of {chain.base!r} -> "
                           f"{chain.tip!r} does not reproduce the URDF (max error {err:.3g})")
