"""A calibration with the user's modelling choices, each given or chosen on data not fitted.

The choices, in the order they are made (``probcal calibrate`` and ``probcal batch
calibrate`` both run this):

1. the revolute joint-reading sigma: sensors.yaml's, a given one, or ``auto``
   (:func:`probcal.selection.select_joint_sigma`, with the full model);
2. the model rung: ``full`` (the plain calibration, its ``prior`` an absolute prior), a
   given rung, or ``auto`` (:func:`probcal.selection.calibrate_model`);
3. the deflecting joints: none, given names, or ``auto``
   (:func:`probcal.selection.select_deflection`, with the rung of step 2);
4. optionally the predictive check (:func:`probcal.selection.predictive_variance_factor`).

"Data not fitted" is a validation dataset when one is given, else K-fold
cross-validation over the training poses. Angles and lengths are SI here; the ``parse_*``
helpers read the command line's texts (bare numbers in the dataset's units, or with a
unit: ``0.5mrad``, ``1mm``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from probcal.dataset import Dataset
from probcal.errors import ProbcalError
from probcal.selection import MODELS
from probcal.units import Units, shown_length

#: rad: a joint-reading sigma above this is taken for a wrong unit (28.6 deg)
MAX_JOINT_SIGMA = 0.5


@dataclass(frozen=True)
class Choices:
    """What to estimate and how to choose it (SI)."""

    model: str = "full"                        # one of MODELS
    prior: tuple | None = None                 # (length m, angle rad) tolerances
    joint_sigma: float | str | None = None     # rad, "auto", or None: sensors.yaml's
    deflection: tuple | str | None = None      # joint names, "auto", or None
    gravity: tuple | None = None               # direction in frame 0 (default -z)
    folds: int = 5                             # cross-validation folds
    predictive_cv: bool = False

    def check(self) -> None:
        """A ProbcalError naming the option for a combination that cannot work."""
        if self.model not in MODELS:
            raise ProbcalError(None, f"unknown model {self.model!r} (use {', '.join(MODELS)})")
        if self.prior is not None and self.model in ("frames", "offsets", "flange"):
            raise ProbcalError(None, f"--prior has no effect with --model {self.model} (it "
                                     f"is a prior for --model full, the tolerance of prior "
                                     f"and auto)")
        if self.gravity is not None and self.deflection is None:
            raise ProbcalError(None, "--gravity has no effect without --deflection")
        if self.deflection is not None and self.deflection != "auto" and \
                not self.deflection:
            raise ProbcalError(None, "--deflection names no joint (comma-separated joint "
                                     "names, or auto)")
        absolute_prior = self.prior is not None and self.model == "full"
        if self.deflection == "auto" and absolute_prior:
            raise ProbcalError(None, "--deflection auto cannot score the absolute --prior of "
                                     "--model full; use --model prior --prior LENGTH,ANGLE")
        if self.predictive_cv and absolute_prior:
            raise ProbcalError(None, "--predictive-cv cannot cross-validate the absolute "
                                     "--prior of --model full; use --model prior --prior "
                                     "LENGTH,ANGLE")
        if isinstance(self.joint_sigma, str) and self.joint_sigma != "auto":
            raise ProbcalError(None, f"--joint-sigma must be a number or auto, got "
                                     f"{self.joint_sigma!r}")
        if isinstance(self.joint_sigma, float) and not self.joint_sigma > 0:
            raise ProbcalError(None, f"--joint-sigma must be positive, got {self.joint_sigma}")

    @property
    def chooses_model(self) -> bool:
        """Whether the model (a rung, or a prior's tolerance) is chosen on data not fitted."""
        return self.model == "auto" or (self.model == "prior" and self.prior is None)

    @property
    def selecting(self) -> bool:
        """Whether anything is chosen on data not fitted (so folds matter)."""
        return self.model in ("auto", "prior") or self.joint_sigma == "auto" or \
            self.deflection == "auto" or self.predictive_cv

    def check_folds(self, given: int | None, validation: bool = False) -> None:
        """A ProbcalError when ``--folds`` was ``given`` but nothing is cross-validated: no
        choice made without ``validation`` data, and no --predictive-cv."""
        if given is not None and not (self.predictive_cv or (self.selecting and not validation)):
            raise ProbcalError(None, "--folds has no effect here: it is the cross-validation "
                                     "of --model auto|prior, --joint-sigma auto or --deflection "
                                     "auto without --validation, or of --predictive-cv")


@dataclass
class Outcome:
    """The calibration and the record of each choice made on data (None: not chosen)."""

    result: object                              # probcal.results.Result
    joint_sigma: dict | None = None             # fit.yaml joint_sigma_selection
    model: object = None                        # probcal.selection.Selection
    deflection: dict | None = None              # fit.yaml deflection_selection

    def tables(self, units: Units) -> str:
        """The selection tables, as ``probcal calibrate`` prints them before its summary."""
        from probcal import selection
        out = []
        if self.joint_sigma is not None:
            out.append(selection.joint_sigma_text(self.joint_sigma))
        if self.model is not None:
            out.append(self.model.text(units))
        if self.deflection is not None:
            out.append(selection.deflection_text(self.deflection))
        rounds = self.result.fit.get("choice_rounds")
        if rounds:
            out.append(rounds_text(rounds, units, (self.deflection or {}).get("criterion")))
        return "\n".join(out)


def rounds_text(rounds: list, units: Units, criterion: str | None = None) -> str:
    """fit.yaml ``choice_rounds`` as aligned lines (the tables above are the chosen
    round's). ``criterion``: what the scores are ('validation' or 'cross-validation')."""
    from probcal.selection import _length

    def model(r) -> str:              # a prior's tolerance in the terminal's units (mm)
        tol = r.get("tolerance")
        if not tol:
            return r["model"]
        length, name = shown_length(tol["length"], units.length)
        return f"prior {length:.4g} {name} / {tol['angle']:.4g} {units.angle}"
    rounds = [{**r, "model": model(r)} for r in rounds]
    w = max([len("model")] + [len(r["model"]) for r in rounds])
    head = {"validation": "valid. RMSE", "cross-validation": "CV RMSE"}.get(criterion,
                                                                              "score")
    lines = ["rounds of choices: joint sigma and model chosen again with the deflecting "
             "joints in the model (a tie goes to the earlier round)",
             f"  {'round':>5}  {'joint sigma':>14}  {'model':<{w}} {head:>11}  "
             f"deflecting joints"]
    for k, r in enumerate(rounds, start=1):
        mark = "  <- chosen" if r["chosen"] else ""
        lines.append(f"  {k:>5}  {r['joint_sigma']:>10.4g} {units.angle:<3}  "
                     f"{r['model']:<{w}} {_length(r['score_rmse'], units.length, 8)}  "
                     f"{', '.join(r['deflection']) or 'none'}{mark}")
    return "\n".join(lines)


#: ``auto`` deflection with another ``auto`` choice: at most this many rounds of choices
MAX_CHOICE_ROUNDS = 3


def calibrate_with(dataset: Dataset, choices: Choices, methods=None, *,
                   validation: Dataset | None = None, progress=None, **kwargs) -> Outcome:
    """Calibrate ``dataset`` as ``choices`` say (module docstring). ``validation``: the
    dataset to choose on (default: cross-validation); ``progress``: None or a callable
    told each step of the choices as a short text; other keywords (robust, robust_k,
    max_iterations, reweight, wrench_span) go to :func:`probcal.calibration.calibrate`.
    The result's fit.yaml records each choice and, with ``validation``, its score there.

    With ``deflection="auto"`` and the joint sigma or the model also ``auto``, the first
    round chooses the sigma and the model without deflection, whose unmodelled error then
    dominates their scores; so while deflecting joints are chosen, the sigma and the model
    are chosen again with them in the model and the joints again with the new rung, until
    a round repeats its choices (at most :data:`MAX_CHOICE_ROUNDS`). The round with the
    smallest score wins; fit.yaml ``choice_rounds`` lists every round."""
    from probcal import selection

    choices.check()
    if choices.predictive_cv or (choices.selecting and validation is None):
        selection.check_fold_count(dataset, choices.folds)     # before any progress line
    kwargs = dict(kwargs)
    if choices.gravity is not None:
        kwargs["gravity"] = tuple(choices.gravity)
    fixed = None if choices.deflection in (None, "auto") else list(choices.deflection)
    iterate = choices.deflection == "auto" and (choices.joint_sigma == "auto" or
                                                choices.chooses_model)
    rounds, seen, joints = [], set(), fixed
    say = progress or (lambda text: None)
    for k in range(MAX_CHOICE_ROUNDS if iterate else 1):
        step = (lambda text, k=k: say(f"round {k + 1} of choices: {text}")) if iterate \
            else say
        done = _one_round(dataset, choices, methods, validation, kwargs, joints, step)
        rounds.append(done)
        key = done.key
        if not iterate or not done.joints or key in seen or \
                sorted(done.joints) == sorted(joints or ()):
            break                       # nothing to add, a repeat, or a fixed point
        seen.add(key)
        joints = list(done.joints)
    best = min(rounds, key=lambda r: round(r.score, 12)) if len(rounds) > 1 else rounds[0]
    result = best.result
    if len(rounds) > 1:
        units = dataset.arm.units
        result.fit["choice_rounds"] = [r.entry(units, r is best) for r in rounds]
        seconds = result.fit["seconds"]
        seconds["with_selection"] = sum(r.seconds for r in rounds)
    dataset, sigma_info, chosen, deflection_info = (best.dataset, best.sigma_info,
                                                    best.chosen, best.deflection_info)
    if result.deflection is not None:
        kwargs["deflection"] = [dataset.arm.joints[j].name for j in result.deflection.joints]
    if choices.predictive_cv:
        say(f"the predictive variance factor by {choices.folds}-fold cross-validation")
        result.fit["predictive_variance"] = selection.predictive_variance_factor(
            dataset, result, methods, folds=choices.folds, **kwargs)
    return Outcome(result=result, joint_sigma=sigma_info, model=chosen,
                   deflection=deflection_info)


@dataclass(eq=False)
class _Round:
    """One round of choices: the dataset with its joint sigma, the fit and the records."""

    dataset: Dataset
    result: object
    sigma_info: dict | None
    chosen: object
    deflection_info: dict | None
    joints: tuple                  # the deflecting joints chosen (names)
    score: float                   # the last choice's score on data not fitted (SI)
    seconds: float

    @property
    def key(self) -> tuple:
        from probcal import selection
        rung, _ = selection._candidate_of(self.result)
        return (float(self.dataset.sensors.joints["sigma"]), rung, tuple(sorted(self.joints)))

    def entry(self, units: Units, chosen: bool) -> dict:
        """fit.yaml's ``choice_rounds`` row (the dataset's units)."""
        from probcal import selection
        rung, _ = selection._candidate_of(self.result)
        entry = {"joint_sigma": float(self.dataset.sensors.joints["sigma"]) / units.angle_scale,
                 "model": rung.label(units), "deflection": list(self.joints),
                 "score_rmse": self.score / units.length_scale, "chosen": bool(chosen)}
        if rung.tolerance is not None:
            entry["tolerance"] = {"length": rung.tolerance[0] / units.length_scale,
                                  "angle": rung.tolerance[1] / units.angle_scale}
        return entry


def _one_round(dataset, choices: Choices, methods, validation, kwargs: dict,
               joints, say=lambda text: None) -> _Round:
    """The joint sigma, the model and the deflecting joints, each as ``choices`` say, with
    ``joints`` (names or None) in the model while the first two are chosen; ``say`` is
    told each search as it starts."""
    import time

    from probcal import selection
    from probcal.calibration import calibrate

    t0 = time.perf_counter()
    kwargs = dict(kwargs)
    if joints:
        kwargs["deflection"] = list(joints)
    folds = choices.folds
    on = "on the validation data" if validation is not None else \
        f"by {folds}-fold cross-validation"
    with_ = f", {', '.join(joints)} deflecting" if joints else ""
    sigma_info = None
    if choices.joint_sigma == "auto":
        say(f"choosing the joint sigma {on}{with_}")
        sigma, sigma_info = selection.select_joint_sigma(
            dataset, methods, validation=validation, folds=folds, **kwargs)
        dataset = selection.with_joint_sigma(dataset, sigma)
    elif choices.joint_sigma is not None:
        dataset = selection.with_joint_sigma(dataset, float(choices.joint_sigma))
    chosen = None
    prior = choices.prior
    if choices.model == "full":
        # the plain calibration (its prior is an absolute prior)
        result = calibrate(dataset, methods, dh_prior_sigma=prior, **kwargs)
        if prior is not None:
            u = dataset.arm.units
            result.fit["dh_prior"] = {"length": prior[0] / u.length_scale,
                                      "angle": prior[1] / u.angle_scale,
                                      "length_unit": u.length, "angle_unit": u.angle}
    else:
        if choices.chooses_model:
            say(f"choosing the model {on}{with_}")
        result, chosen = selection.calibrate_model(
            dataset, choices.model, methods, tolerance=prior, validation=validation,
            folds=folds,
            tolerances=[prior] if prior is not None else selection.DEFAULT_TOLERANCES,
            **kwargs)
    score = float(chosen.table.loc[chosen.table["chosen"], "score_rmse"].iloc[0]) \
        if chosen is not None else float("nan")
    if joints:                 # what the two searches had in their model (printed, kept)
        if sigma_info is not None:
            sigma_info["deflection"] = list(joints)
        if chosen is not None:
            chosen.deflection = tuple(joints)
    deflection_info = None
    chosen_joints = tuple(joints or ())
    if choices.deflection == "auto":
        rung, _ = selection._candidate_of(result)
        say(f"choosing the deflecting joints {on}, model {rung.label(dataset.arm.units)}")
        previous = result.fit
        kwargs.pop("deflection", None)
        result, deflection_info = selection.select_deflection(
            dataset, rung, methods, validation=validation, folds=folds, **kwargs)
        if "model_selection" in previous:               # the rung chosen before the joints
            result.fit["model_selection"] = previous["model_selection"]
        result.fit["deflection_selection"] = deflection_info
        seconds = result.fit["seconds"]
        seconds["with_selection"] = previous["seconds"].get(
            "with_selection", previous["seconds"]["total"]) + deflection_info["seconds"]
        chosen_joints = tuple(deflection_info["chosen"])
        step = [r for r in deflection_info["steps"] if r["joints"] == list(chosen_joints)]
        score = step[-1]["score_rmse"] * dataset.arm.units.length_scale
    if validation is not None and (chosen is None or deflection_info is not None):
        result.fit["validation"] = selection.validation_score(result, validation)
    if choices.joint_sigma is not None:
        result.fit["joint_sigma"] = (dataset.sensors.joints["sigma"]
                                     / dataset.arm.units.angle_scale)
    if sigma_info is not None:
        result.fit["joint_sigma_selection"] = sigma_info
        seconds = result.fit["seconds"]                # the whole selection, both searches
        seconds["with_selection"] = seconds.get("with_selection", seconds["total"]) + \
            sigma_info["seconds"]
    return _Round(dataset=dataset, result=result, sigma_info=sigma_info, chosen=chosen,
                  deflection_info=deflection_info, joints=chosen_joints, score=score,
                  seconds=time.perf_counter() - t0)


# --- the command line's texts ----------------------------------------------------------
def parse_prior(text, units: Units) -> tuple:
    """``LENGTH,ANGLE`` (bare numbers in ``units``, or with units: ``1mm,0.5deg``) -> SI
    (length, angle)."""
    from probcal.importers import parse_quantity

    parts = str(text).split(",")
    if len(parts) != 2:
        raise ProbcalError(None, f"--prior must be LENGTH,ANGLE, got {text!r}")
    try:
        length = parse_quantity(parts[0], "length", units.length)
        angle = parse_quantity(parts[1], "angle", units.angle)
    except ProbcalError as e:
        raise ProbcalError(None, f"--prior: {e.message}") from None
    if not (length > 0 and angle > 0):
        raise ProbcalError(None, f"--prior tolerances must be positive, got {text!r}")
    if not (length < 1e3 and angle < 2 * math.pi):
        raise ProbcalError(None, f"--prior {text!r} is no manufacturing tolerance (at most "
                                 f"1 km and one turn): a wrong unit?")
    return length, angle


def parse_joint_sigma(text, units: Units, *, allow_zero: bool = False) -> float | str:
    """``auto``, or a revolute joint sigma (a bare number in ``units``' angle, or with a
    unit: ``0.5mrad``) -> "auto" or rad; with ``allow_zero``, 0 (no joint noise) too."""
    from probcal.importers import parse_quantity

    if str(text).strip() == "auto":
        return "auto"
    try:
        sigma = parse_quantity(text, "angle", units.angle)
    except ProbcalError as e:
        raise ProbcalError(None, f"--joint-sigma: {e.message}") from None
    if allow_zero and sigma == 0:
        return 0.0
    if not sigma > 0:
        raise ProbcalError(None, f"--joint-sigma must be positive, got {text}")
    if not sigma < MAX_JOINT_SIGMA:
        raise ProbcalError(None, f"--joint-sigma {text} is no joint-reading noise (above "
                                 f"{MAX_JOINT_SIGMA} rad): a wrong unit?")
    return sigma


def parse_deflection(text) -> tuple | str:
    """``auto``, or comma-separated joint names -> "auto" or a tuple of names."""
    if str(text).strip() == "auto":
        return "auto"
    names = tuple(n.strip() for n in str(text).split(","))
    if not any(names):
        raise ProbcalError(None, "--deflection names no joint (comma-separated joint "
                                 "names, or auto)")
    if "auto" in names:
        raise ProbcalError(None, f"--deflection is auto or joint names, not both: {text!r}")
    if not all(names):
        raise ProbcalError(None, f"--deflection has an empty joint name: {text!r}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ProbcalError(None, f"--deflection names {', '.join(repeated)} twice")
    return names


def parse_gravity(text) -> tuple:
    """``X,Y,Z`` -> a direction (3 finite numbers, not all zero)."""
    parts = str(text).split(",")
    try:
        g = [float(v) for v in parts]
    except ValueError:
        g = []
    if len(g) != 3 or not all(abs(v) < float("inf") for v in g) or \
            max(abs(v) for v in g) < 1e-300:
        raise ProbcalError(None, f"--gravity must be three numbers X,Y,Z (a direction in "
                                 f"frame 0, not zero), got {text!r}")
    return tuple(g)
