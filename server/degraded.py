"""Joint 2 on one servo: the degraded mode of the master/slave pair (issue 18).

Joint 2 is driven by two MX-106 that share its torque. Stretched, the arm needs about
11 N·m there; one MX-106 gives :data:`~hardware.servos.MX106_PEAK_NM` for a few tens
of seconds and :data:`~hardware.servos.MX106_HOLD_NM` for good. So what the console does
when one of them warns or goes decides whether the arm falls:

* **Early warning** (the alarm book's overheat warning on either J2 servo), free: the
  approach is stopped (the setpoint dropped) and the arm moves J3 and J5 to a pose whose
  joint-2 load one servo can hold, along a collision-free straight joint path (the
  planner's certified segment check) or, where none is clear, a path the planner plans
  (:meth:`server.planning.Planner.submit_move`); then it holds there on both servos,
  which carry half of that each and cool. Latched: it stays latched (the magnet holds the
  tool on the wall) and the alarm says so.
* **Sudden loss** (a J2 servo at Torque Limit 0), free or parked: the command map puts
  joint 2's whole torque on the live servo (the lost one is commanded nothing), capped
  at its peak so that its own overload timer never runs; and the arm folds J3 and J5
  (:class:`controller.fold.FoldSearch`, searched in slices over the first ticks) to bring
  joint 2's load under the holding value, or under the peak and from there under the
  holding value, and holds there. Latched: it stays latched, joint 2 on the live
  servo within its peak. The alarm says what is held, what is not and what to do.
* Resume after a loss only through the guards (:mod:`server.guards`): the lost servo
  blocks it until the pair is recovered together; once both have torque again the
  degraded mode ends and the loop re-seeds its hold where the arm is.

The loop thread owns this object (one owner of the arm); it calls :meth:`J2Pair.observe`
once per reading, :meth:`J2Pair.command` where the law would run, and
:meth:`J2Pair.shape` on every command it sends.
"""

from __future__ import annotations

import logging
import math
from concurrent.futures import Future
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from controller.fold import (
    FoldGoal,
    FoldParams,
    FoldSearch,
    FoldStage,
    fold_load_nm,
    fold_path,
    joint2_load_nm,
    judge_fold,
)
from controller.impedance import ArmState, ControlCommand
from controller.j2guard import HOLD_MARGIN_NM, LOSS_TOOL_DROPS_M, loss_stages
from controller.j2guard import PEAK_MARGIN_NM as GUARD_PEAK_MARGIN_NM
from controller.model import ArmModel
from controller.park import ParkGains, ParkMemory, park_step, start_park, start_route
from controller.path import JointPath
from hardware.backend import JointReading
from hardware.servos import (
    DESIGN_AMBIENT_C,
    MX106_HOLD_NM,
    MX106_PEAK_NM,
    MX106_PEAK_S,
    MX_106,
    SERVOS,
    steady_temperature_c,
    time_to_temperature_s,
)
from server.alarms import Alarm, AlarmKind
from server.planning import Planner

if TYPE_CHECKING:
    from controller.collision import CollisionModel

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: Bus indices of the J2 pair (master, slave).
J2_SERVOS: tuple[int, int] = (1, 2)
#: A fold aims this far under its bound [N·m]: the payload margin covers the model's
#: error, this the joint PD's (it stops short of the goal by what the nominal gravity
#: misses over its stiffness) and the reading's. Defined with the stages in
#: :mod:`controller.j2guard`, whose planner guard proves the same folds.
LOAD_MARGIN_NM = HOLD_MARGIN_NM
#: How much lower a fold after a loss may leave the tool [m], best first: 2 cm, else 3.5
#: (:data:`controller.j2guard.LOSS_TOOL_DROPS_M`). Allowing 15 and 40 cm as well was
#: measured worse: the lowered folds became the worst falls of the bench and saved no case
#: that fell.
FOLD_TOOL_DROPS_M: tuple[float, ...] = LOSS_TOOL_DROPS_M
#: Fold candidates judged per tick (a segment check counts as 10) once a search is
#: needed (a loss the standby fold does not cover, an early warning, a second fold):
#: ≈ 5 ms of a 10 ms period, so no tick waits on a search; the whole grid takes at most
#: ≈ 0.2–0.4 s while the arm holds.
FOLD_SEARCH_WORK = 40
#: Fold candidates judged per tick for the **standby fold** while the pair is normal and
#: the arm free (≈ 1 ms of a 10 ms period): the fold a loss would take from the pose the
#: arm is at, kept ready so that the fold starts in the tick that reads the loss.
STANDBY_WORK = 8
#: The standby fold is searched again once the arm moved this far from where it was
#: searched for [rad, max-norm]; below, a ready one is kept (at rest: searched once).
STANDBY_MOVED_RAD = 0.05
#: The last resort's allowance for the tool's dip [m]: when no fold keeps the 2–3.5 cm and
#: joint 2 is short, it falls to whatever is under it (measured: 1.08 m onto the robot
#: body), so a fold that dips the tool 10 cm on the way is the lesser fall.
LAST_DROP_M = 0.10
#: ... and its load bound: joint 2 sagged this much [rad], this far under the peak [N·m].
LAST_SAG_RAD = 0.1
LAST_MARGIN_NM = 0.5
#: A first fold under the peak aims this far under it [N·m]: the live servo must also
#: win back what joint 2 sagged while the fold moved (:data:`controller.j2guard.PEAK_MARGIN_NM`).
PEAK_MARGIN_NM = GUARD_PEAK_MARGIN_NM
#: The fold's joint gains: the park's, faster (the tank is cluttered, but a fold is a
#: short, collision-checked move and a slow one lets joint 2 sag).
FOLD_GAINS = ParkGains(
    speed_rad_s=2.0,
    accel_rad_s2=10.0,
    stiffness_nm_rad=np.array([15.0, 40.0, 40.0, 6.0, 25.0, 2.0]),
    route_max_lag_rad=0.3,
    route_slow_lag_rad=0.15,
)
#: How much lower the tool may end after an early-warning move [m]: both servos still
#: work, so the move is controlled all the way and need not keep the tool's height.
RELIEF_TOOL_DROP_M = 1.0
#: Clearance of a pose the planner is asked to plan an early-warning move to [m]: above
#: its transit margin (``PlannerLimits.clearance_margin_m``, 2 cm) and the check's slack.
PLANNED_GOAL_CLEARANCE_M = 0.03
#: The slower gains of an early-warning move (both servos still work: no hurry).
RELIEF_GAINS = ParkGains(
    speed_rad_s=0.5,
    accel_rad_s2=1.0,
    # Stiffer on J3 and J5 than the park (15, 6): the PD has no integral, and a fold that
    # stops 0.1 rad short (the park's J5) misses its load bound by 0.3 N·m (measured).
    stiffness_nm_rad=np.array([15.0, 30.0, 40.0, 6.0, 25.0, 2.0]),
)


class J2Mode(StrEnum):
    """What the pair is doing."""

    NORMAL = "normal"
    #: Early warning: moving to a pose one servo could hold (both servos still on).
    RELIEF = "relief"
    #: One servo lost, free: folding, then holding the fold.
    FOLD = "fold"
    #: One servo lost, latched: the magnet holds the tool; joint 2 on the live servo.
    LATCHED = "latched"
    #: Both lost: joint 2 is limp; nothing here can hold it.
    LIMP = "limp"


@dataclass(frozen=True, kw_only=True)
class J2Notice:
    """What the loop must do or say after :meth:`J2Pair.observe`.

    Attributes:
        message: The joint-2 alarm's text (what is held, what is not, what to do);
            empty: clear the alarm.
        critical: The alarm's severity is critical (a servo lost), else a warning.
        drop_target: Stop the approach: drop the setpoint (the module moves the arm).
    """

    message: str
    critical: bool
    drop_target: bool = False


class J2Pair:
    """The degraded-mode state of joint 2's servo pair (loop thread only).

    Args:
        arm: The nominal model.
        planner: The console's planner: its collision model proves folds collision-free,
            and it plans an early-warning move where no straight one is clear. ``None``:
            no fold is proved and none is made (the arm holds where it is, joint 2 on
            the live servo, and the alarm says so).
        peak_nm: What the live servo may give for a few seconds [N·m].
        hold_nm: What it may give for good [N·m].
        params: The fold search.
    """

    def __init__(
        self,
        arm: ArmModel,
        planner: Planner | None,
        *,
        peak_nm: float = MX106_PEAK_NM,
        hold_nm: float = MX106_HOLD_NM,
        params: FoldParams | None = None,
    ) -> None:
        self.arm = arm
        self.planner = planner
        collision = None if planner is None else planner.collision
        self.collision = collision
        self._cdata = None if collision is None else collision.create_data()
        self._data = arm.create_data()
        self.peak_nm = peak_nm
        self.hold_nm = hold_nm
        self.params = replace(params or FoldParams(), joint2_peak_nm=peak_nm)
        self.mode = J2Mode.NORMAL
        #: Bus index of the live servo while one is lost.
        self.live: int | None = None
        self._goal: FoldGoal | None = None
        self._memory: ParkMemory | None = None
        self._hold_q: FloatArray | None = None
        self._arrived = False
        self._handback = False
        self._warned = False
        self._folded_notice = False
        self._future: Future[JointPath | None] | None = None
        self._search: FoldSearch | None = None
        self._search_done_notice = False
        self._load_at_loss = 0.0
        self._no_path = False
        self._lost_name = ""
        self._cause = ""
        self._since_s = 0.0
        self._message = ""
        self._load_now = 0.0
        self._latched_limp = False
        self._latched_now = False
        self._hot_c = 0.0
        self._relief_load = 0.0
        self._search_params = self.params
        #: The standby fold: its search under way, and the last one done.
        self._standby: FoldSearch | None = None
        self._standby_ready: tuple[FloatArray, FoldGoal | None, FoldStage | None] | None = None
        #: Where the search under way is for (``loss``, ``second``, ``relief``,
        #: ``relief_planned``), and a notice for the next :meth:`observe`.
        self._search_for = ""
        self._queued: J2Notice | None = None
        #: How the fold of the last loss was found (``standby``, ``search``): for tests
        #: and the bench.
        self.fold_source = ""
        #: When and how the last loss's search ended (for the bench).
        self.fold_found: dict[str, Any] | None = None

    def remount(self, arm: ArmModel, collision: CollisionModel | None) -> None:
        """The arm re-mounted where the carriage stopped: its model and the collision
        model folds are proved on (the planner's is the old stop's until then)."""
        self.arm = arm
        self._data = arm.create_data()
        self.collision = collision
        self._cdata = None if collision is None else collision.create_data()

    # --- the command map -------------------------------------------------------------------

    @property
    def active(self) -> bool:
        """One servo of the pair is lost (the command map is changed)."""
        return self.live is not None

    @property
    def master_share(self) -> float:
        """The fraction of joint 2's torque the master gives (1: master alone, 0: slave)."""
        if self.live is None:
            return 0.5
        return 1.0 if self.live == J2_SERVOS[0] else 0.0

    def status(self) -> dict[str, Any] | None:
        """The degraded state for the state frame (``None`` while the pair is normal):
        ``mode``, ``lost_servo``, ``live_servo``, ``cause``, ``since_s``, joint 2's load
        bound now (``load_nm``, the nominal model plus the payload margin) against what
        the live servo gives (``hold_nm`` for good, ``peak_nm`` for a few seconds), and in
        words ``held`` (what holds and by what), ``not_held`` (what does not, or what
        will not for good) and ``action`` (what the operator should do); ``message`` is
        the ``joint2`` alarm's text."""
        if self.mode is J2Mode.NORMAL:
            return None
        live = None if self.live is None else SERVOS[self.live].name
        lost = self._lost_name or None
        load, hold, peak = self._load_now, self.hold_nm, self.peak_nm
        recover = (
            f"let {lost} cool to 75 °C, recover the J2 pair (both together), then resume; "
            "or e-stop to park"
        )
        if self.mode is J2Mode.RELIEF:
            held = "every joint, joint 2 on both servos (one of them warns of heat)"
            not_held = "the approach: stopped; the arm moves J3 and J5 to a pose one servo can hold"
            action = "let the pair cool, then send the setpoint again; or e-stop to park"
        elif self.mode is J2Mode.LATCHED:
            held = (
                f"the tool on the wall by the magnet; joint 2 on {live} alone "
                f"(at most {peak:.1f} N·m); the other joints"
            )
            not_held = (
                f"the arm off the wall: free, joint 2 would need {load:.1f} N·m"
                + (f", more than {live} holds for good ({hold:.1f} N·m)" if load > hold else "")
                + ": do not release the latch"
            )
            action = recover
        elif self.mode is J2Mode.LIMP:
            held = "J1, J3, J4, J5 and J6" + (
                "; the magnet holds the tool on the wall" if self._latched_limp else ""
            )
            not_held = "joint 2: both servos are shut down, it is limp"
            action = (
                "let both J2 servos cool to 75 °C, recover the J2 pair (both together), "
                "then resume; or e-stop to park"
            )
        else:
            folding = self._search is not None or (self._memory is not None and not self._arrived)
            held = f"J1, J4 and J6; joint 2 on {live} alone (at most {peak:.1f} N·m); " + (
                "J3 and J5 fold to shorten joint 2's lever" if folding else "J3 and J5"
            )
            if load > peak:
                not_held = (
                    f"joint 2 fully: its load {load:.1f} N·m is above {live}'s "
                    f"{peak:.1f} N·m peak, it sags" + (" until the fold is done" if folding else "")
                )
            elif load > hold:
                not_held = (
                    f"joint 2 for good: its load {load:.1f} N·m is above the {hold:.1f} N·m "
                    f"{live} holds for good, it heats toward 80 °C"
                )
            else:
                not_held = (
                    f"nothing now: joint 2's load {load:.1f} N·m is within the {hold:.1f} N·m "
                    f"{live} holds for good; the setpoint is dropped"
                )
            action = recover
        return {
            "mode": self.mode.value,
            "lost_servo": lost,
            "live_servo": live,
            "cause": self._cause or None,
            "since_s": round(self._since_s, 3),
            "load_nm": round(load, 2),
            "hold_nm": round(hold, 2),
            "peak_nm": round(peak, 2),
            "held": held,
            "not_held": not_held,
            "action": action,
            "message": self._message,
        }

    def shape(self, torque_nm: FloatArray) -> FloatArray:
        """Joint torques as sent: joint 2 capped at what the live servo gives."""
        if self.live is None:
            return torque_nm
        out = np.array(torque_nm, dtype=np.float64)
        out[1] = float(np.clip(out[1], -self.peak_nm, self.peak_nm))
        return out

    # --- observing the servos ----------------------------------------------------------------

    def observe(
        self,
        t_s: float,
        reading: JointReading,
        changed: list[Alarm],
        *,
        latched: bool,
        may_move: bool,
    ) -> J2Notice | None:
        """Follow the pair from one reading; what the loop must do or say, if anything.

        Args:
            t_s: Time [s].
            reading: The servos now.
            changed: The alarms this reading changed.
            latched: The magnet holds the tool on the wall.
            may_move: The law is in charge (running or a protective stop's hold, torque
                on): a fold or a relief move may start.
        """
        mode = self.mode
        self._latched_now = latched
        notice = self._observe(t_s, reading, changed, latched=latched, may_move=may_move)
        if notice is None and self._queued is not None:
            notice, self._queued = self._queued, None
        if self.mode is not mode:
            self._since_s = t_s
            self._latched_limp = latched
        if self.mode is not J2Mode.NORMAL:
            q = np.asarray(reading.q_rad, dtype=np.float64)
            self._load_now = joint2_load_nm(self.arm, self._data, q, self.params.payload_margin_kg)
        if notice is not None:
            self._message = notice.message
        return notice

    def _observe(
        self,
        t_s: float,
        reading: JointReading,
        changed: list[Alarm],
        *,
        latched: bool,
        may_move: bool,
    ) -> J2Notice | None:
        down = [i for i in J2_SERVOS if reading.torque_limit[i] <= 0.0]
        q = np.asarray(reading.q_rad, dtype=np.float64)
        if self._no_path:
            self._no_path = False
            return J2Notice(
                message="A J2 servo warms toward 80 °C: the approach is stopped and the arm "
                "holds here; the planner found no collision-free path to a pose one servo "
                "can hold: park now (e-stop), before a servo shuts down.",
                critical=False,
            )
        if self._search_done_notice and len(down) == 1 and self.live is not None:
            self._search_done_notice = False
            if not (self._folded_notice and self._goal is not None):
                return self._search_notice()
        if self._folded_notice and len(down) == 1 and self.live is not None:
            self._folded_notice = False
            return self._folded(q, float(reading.temperature_c[self.live]))
        if not down:
            if self.live is not None or self.mode is J2Mode.LIMP:
                self._reset(handback=True)
                return J2Notice(message="", critical=True)
            if self.mode is J2Mode.NORMAL and may_move and self._new_j2_warning(changed):
                return self._relief(q, reading, latched=latched)
            return None
        if len(down) == 2:
            if self.mode is not J2Mode.LIMP:
                self._reset(handback=False)
                self.mode = J2Mode.LIMP
                return J2Notice(
                    message="J2 master and J2 slave are both shut down: joint 2 is limp and "
                    "nothing holds it; "
                    + (
                        "the magnet holds the tool on the wall. "
                        if latched
                        else "the arm sags onto what is under it. "
                    )
                    + "Recover the J2 pair once both are at or below 75 °C, then resume.",
                    critical=True,
                )
            return None
        lost = down[0]
        live = J2_SERVOS[1] if lost == J2_SERVOS[0] else J2_SERVOS[0]
        if self.live == live:
            return None
        self.live = live
        self._lost_name = SERVOS[lost].name
        errors = int(reading.errors[lost])
        self._cause = "overheat" if errors & 0x04 else ("overload" if errors & 0x20 else "shutdown")
        load = joint2_load_nm(self.arm, self._data, q, self.params.payload_margin_kg)
        live_name = SERVOS[live].name
        held = (
            f"{live_name} now gives all of joint 2's torque, capped at {self.peak_nm:.1f} N·m "
            f"(its peak: about {MX106_PEAK_S:.0f} s before 80 °C) and {self.hold_nm:.1f} N·m "
            "for good"
        )
        todo = (
            f"Do: let {self._lost_name} cool to 75 °C, recover the J2 pair (both together), "
            "then resume; or e-stop to park."
        )
        if latched:
            self.mode = J2Mode.LATCHED
            return J2Notice(
                message=f"{self._lost_name} lost ({self._cause}). The arm stays latched: the "
                f"magnet holds the tool on the wall; {held}; the other joints hold. "
                "Do not release the latch until the pair is recovered: free, joint 2 needs "
                f"{load:.1f} N·m here. " + todo,
                critical=True,
            )
        self.mode = J2Mode.FOLD
        if not may_move:
            return J2Notice(
                message=f"{self._lost_name} lost ({self._cause}); {held}. The loop is not "
                "in control of the arm (parking or stopped): no fold. " + todo,
                critical=True,
            )
        self._goal = None
        self._memory = None
        self._arrived = False
        self._hold_q = q.copy()
        self._load_at_loss = load
        self._standby = None
        if self.collision is None or self._cdata is None:
            self._arrived = True
            what = "no collision model to prove a fold (no planner): joint 2 holds where it is"
        elif (goal := self._from_standby(q)) is not None and (
            load > self.peak_nm or self._first_stage(goal)
        ):
            # Joint 2 short (it sags until the fold), or the standby is as good as a
            # search could find (the first stage): no tick to lose.
            # The standby fold, checked from here (one segment): it starts this tick.
            self.fold_source = "standby"
            self._goal = goal
            self._search_done_notice = True
            what = f"joint 2 carries {load:.1f} N·m here; folding J3 and J5 at once"
        else:
            # Searched in slices over the next ticks (the loop keeps its period); the
            # arm holds meanwhile, joint 2 on the live servo at most at its peak.
            self.fold_source = "search"
            self._search_for = "loss"
            self._search = FoldSearch(
                self.arm,
                self._data,
                self.collision,
                self._cdata,
                q,
                self._stages(),
                self.params,
                # Beyond the peak joint 2 is already sagging: the first fold that helps.
                first_found=load > self.peak_nm,
            )
            what = (
                f"joint 2 carries {load:.1f} N·m here; finding a collision-free fold of J3 and J5"
            )
        return J2Notice(
            message=f"{self._lost_name} lost ({self._cause}): the setpoint is dropped; "
            f"{held}; {what}; J1, J2, J4 and J6 hold. " + todo,
            critical=True,
        )

    def _from_standby(self, q: FloatArray) -> FoldGoal | None:
        """The standby fold, moved to the pose ``q`` and checked from there (its J3 and
        J5 goal as they were, else its J3 and J5 motion from here): the load bound of
        its stage, the tool's height along the way and the straight segment; ``None``
        if there is none or it fails."""
        ready = self._standby_ready
        if ready is None or self.collision is None or self._cdata is None:
            return None
        q0, best, stage = ready
        if best is None or stage is None:
            return None
        if best.motion_rad == 0.0:
            # The pose needed no fold: is this one still within the bound?
            load = fold_load_nm(self.arm, self._data, q, self.params, q_from_rad=q)
            if load > stage.bound_nm:
                return None
            return FoldGoal(
                q_rad=q.copy(), load_nm=load, load_from_nm=load, motion_rad=0.0, tool_rise_m=0.0
            )
        p = self.params
        # Any stage will do here (the loss is now); the worst one bounds the check.
        bound = max(st.bound_nm for st in self._stages())
        drop = max(st.max_tool_drop_m for st in self._stages())
        delta = best.q_rad - q0
        for fold in (best.q_rad, q + delta):
            goal = judge_fold(self.arm, self._data, q, fold, bound, drop, p)
            if goal is None:
                continue
            # One segment check at most (the tick of the loss stays short).
            if not self.collision.segment_clear(
                self._cdata, q, goal.q_rad, p.clearance_m, p.resolution_rad
            ):
                return None
            return goal
        return None

    def _first_stage(self, goal: FoldGoal) -> bool:
        first = self._stages()[0]
        return goal.load_nm <= first.bound_nm and goal.tool_rise_m >= -first.max_tool_drop_m

    def _standby_step(self, state: ArmState) -> None:
        """Keep the standby fold current (normal, free, with a collision model): once
        the arm moved :data:`STANDBY_MOVED_RAD` from where it was found, the last one is
        checked from here (one tick); if it fails, a new one is searched in slices of
        :data:`STANDBY_WORK` (the first fold that helps)."""
        if self.collision is None or self._cdata is None or self._latched_now:
            self._standby = None
            return
        q = np.asarray(state.q_rad, dtype=np.float64)
        if self._standby is None:
            ready = self._standby_ready
            if ready is not None and float(np.max(np.abs(q - ready[0]))) < STANDBY_MOVED_RAD:
                return
            self._standby = FoldSearch(
                self.arm,
                self._data,
                self.collision,
                self._cdata,
                q,
                self._stages(),
                self.params,
                first_found=True,
            )
            return  # the grid's set-up is this tick's work
        search = self._standby
        if search.run(STANDBY_WORK):
            self._standby = None
            stage = None if search.best_stage is None else search.stages[search.best_stage]
            self._standby_ready = (search.q0, search.best, stage)

    def _stages(self) -> tuple[FoldStage, ...]:
        """What a fold after a loss may end at, best first: under what the live servo
        holds for good, else under its peak; the tool kept within 2 cm, else 3.5 cm
        (:func:`controller.j2guard.loss_stages`, which the planner's guard proves)."""
        return loss_stages(self.hold_nm, self.peak_nm)

    def _search_notice(self) -> J2Notice:
        assert self.live is not None
        live_name = SERVOS[self.live].name
        goal, load = self._goal, self._load_at_loss
        todo = (
            f"Do: let {self._lost_name} cool to 75 °C, recover the J2 pair (both together), "
            "then resume; or e-stop to park."
        )
        if goal is None:
            what = (
                f"no collision-free fold of J3 and J5 found; joint 2 holds where it can on "
                f"{live_name} (load {load:.1f} N·m"
                + (
                    f", above its {self.peak_nm:.1f} N·m peak: joint 2 sags)"
                    if load > self.peak_nm
                    else f", above its {self.hold_nm:.1f} N·m for good: it heats)"
                    if load > self.hold_nm
                    else ", within what it holds for good)"
                )
            )
        elif goal.motion_rad == 0.0:
            what = f"joint 2's load here ({load:.1f} N·m) is within what {live_name} holds"
        else:
            what = (
                f"folding J3 and J5 ({goal.motion_rad:.2f} rad, collision-checked"
                + (
                    f", the tool {-goal.tool_rise_m * 100:.0f} cm lower"
                    if goal.tool_rise_m < -0.02
                    else ""
                )
                + f") to bring joint 2's load bound from {goal.load_from_nm:.1f} to "
                f"{goal.load_nm:.1f} N·m"
                + (
                    ""
                    if goal.load_nm <= self.hold_nm
                    else f" (still above its {self.hold_nm:.1f} N·m for good: it heats)"
                )
            )
        return J2Notice(
            message=f"{self._lost_name} lost ({self._cause}): the setpoint is dropped; "
            f"{live_name} gives all of joint 2's torque (at most {self.peak_nm:.1f} N·m); "
            f"{what}; J1, J2, J4 and J6 hold. " + todo,
            critical=True,
        )

    def _folded(self, q: FloatArray, live_c: float) -> J2Notice:
        assert self.live is not None
        load = joint2_load_nm(self.arm, self._data, q, self.params.payload_margin_kg)
        live_name = SERVOS[self.live].name
        todo = (
            f"Do: let {self._lost_name} cool to 75 °C, recover the J2 pair (both together), "
            "then resume; or e-stop to park."
        )
        head = f"{self._lost_name} lost ({self._cause}); the setpoint is dropped. Folded: "
        if load <= self.hold_nm:
            return J2Notice(
                message=head + f"joint 2's load is {load:.1f} N·m, within the "
                f"{self.hold_nm:.1f} N·m {live_name} holds for good: every joint holds, "
                f"joint 2 on {live_name} alone. " + todo,
                critical=True,
            )
        left = time_to_temperature_s(
            MX_106, load, from_c=live_c, to_c=MX_106.temperature_limit_c, ambient_c=DESIGN_AMBIENT_C
        )
        if not math.isfinite(left):
            settles = steady_temperature_c(MX_106, load, DESIGN_AMBIENT_C)
            return J2Notice(
                message=head + f"joint 2's load is {load:.1f} N·m, above the {self.hold_nm:.1f} "
                f"N·m {live_name} holds for good (no collision-free fold lower): it settles "
                f"near {settles:.0f} °C, past the 70 °C warning and short of the 80 °C "
                "shutdown, with no margin for a warmer tank. Recover the J2 pair soon, or "
                "e-stop to park.",
                critical=True,
            )
        return J2Notice(
            message=head + f"joint 2's load is {load:.1f} N·m, above the {self.hold_nm:.1f} "
            f"N·m {live_name} holds for good (no collision-free fold lower): it reaches 80 °C "
            f"in about {left:.0f} s and then joint 2 is limp. Recover the J2 pair before "
            "that, or e-stop to park now.",
            critical=True,
        )

    def _new_j2_warning(self, changed: list[Alarm]) -> bool:
        names = {SERVOS[i].name for i in J2_SERVOS}
        warn = any(
            a.kind == AlarmKind.OVERHEAT_WARNING and a.active and a.source in names for a in changed
        )
        if warn and not self._warned:
            self._warned = True
            return True
        if not any(a.kind == AlarmKind.OVERHEAT_WARNING and a.source in names for a in changed):
            return False
        self._warned = any(
            a.kind == AlarmKind.OVERHEAT_WARNING and a.active and a.source in names for a in changed
        )
        return False

    def _relief(self, q: FloatArray, reading: JointReading, *, latched: bool) -> J2Notice:
        load = joint2_load_nm(self.arm, self._data, q, self.params.payload_margin_kg)
        hot = max(float(reading.temperature_c[i]) for i in J2_SERVOS)
        self._hot_c = hot
        if latched:
            return J2Notice(
                message=f"A J2 servo warms toward 80 °C ({hot:.0f} °C): the arm stays latched "
                "(the magnet holds it on the wall, which takes part of joint 2's load); "
                "finish the measurement and release, or e-stop to park.",
                critical=False,
            )
        if load <= self.hold_nm - LOAD_MARGIN_NM:
            return J2Notice(
                message=f"A J2 servo warms toward 80 °C ({hot:.0f} °C): the approach is "
                f"stopped; joint 2's load here ({load:.1f} N·m) is one servo's to hold: the "
                "arm holds here while the pair cools; then send the setpoint again or park.",
                critical=False,
                drop_target=True,
            )
        if self.collision is None or self._cdata is None:
            return self._relief_none(load)
        # Both servos still work: the arm holds (the law's hold, then this module's) while
        # a fold is searched in slices; a controlled move, so the tool may end lower.
        self.mode = J2Mode.RELIEF
        self._goal = None
        self._memory = None
        self._arrived = False
        self._hold_q = q.copy()
        self._relief_load = load
        self._start_search("relief", q, straight=True)
        return J2Notice(
            message=f"A J2 servo warms toward 80 °C ({hot:.0f} °C): the approach is stopped "
            f"and the arm holds while a collision-free fold of J3 and J5 to a pose one servo "
            f"can hold is found (joint 2's load here {load:.1f} N·m, one servo holds "
            f"{self.hold_nm:.1f} for good).",
            critical=False,
            drop_target=True,
        )

    def _relief_none(self, load: float) -> J2Notice:
        return J2Notice(
            message=f"A J2 servo warms toward 80 °C ({self._hot_c:.0f} °C): the approach is "
            f"stopped and the arm holds here; joint 2 carries {load:.1f} N·m, more than one "
            f"servo holds ({self.hold_nm:.1f} N·m), and no collision-free fold of J3 and J5 "
            "was found: park now (e-stop), before a servo shuts down.",
            critical=False,
            drop_target=True,
        )

    def _start_search(self, purpose: str, q: FloatArray, *, straight: bool = True) -> None:
        """A fold search from ``q`` for ``purpose``, run in slices by :meth:`command`."""
        assert self.collision is not None and self._cdata is not None
        hold = self.hold_nm - LOAD_MARGIN_NM
        params = self.params
        stages = (FoldStage(bound_nm=hold, max_tool_drop_m=params.max_tool_drop_m),)
        if purpose == "loss_last_resort":
            params = replace(params, refuse_adding_start=False, sag_rad=LAST_SAG_RAD)
            stages = (
                FoldStage(bound_nm=self.peak_nm - LAST_MARGIN_NM, max_tool_drop_m=LAST_DROP_M),
            )
        if purpose.startswith("relief"):
            params = replace(params, max_tool_drop_m=RELIEF_TOOL_DROP_M)
            if not straight:
                # The planner only plans to a goal clear by its transit margin.
                params = replace(params, clearance_m=PLANNED_GOAL_CLEARANCE_M)
            stages = (FoldStage(bound_nm=hold, max_tool_drop_m=params.max_tool_drop_m),)
        self._search_for = purpose
        self._search_params = params
        self._search = FoldSearch(
            self.arm,
            self._data,
            self.collision,
            self._cdata,
            q,
            stages,
            params,
            straight=straight,
            first_found=purpose == "loss_last_resort",
        )

    def _reset(self, *, handback: bool) -> None:
        was_moving = self.mode in (J2Mode.FOLD, J2Mode.RELIEF)
        self.mode = J2Mode.NORMAL
        self.live = None
        if self._future is not None:
            self._future.cancel()
            self._future = None
        self._search = None
        self._search_for = ""
        self._search_done_notice = False
        self._queued = None
        self._goal = None
        self._memory = None
        self._hold_q = None
        self._arrived = False
        self._handback = handback and was_moving

    # --- moving the arm --------------------------------------------------------------------------

    def cancel_relief(self) -> bool:
        """The operator sent a new setpoint during an early-warning move: hand the arm back
        to the law (True if a move was cancelled; the loop re-seeds its hold)."""
        if self.mode is not J2Mode.RELIEF:
            return False
        self._reset(handback=False)
        return True

    def take_handback(self) -> bool:
        """Whether the module just gave the arm back to the law (the loop then re-seeds the
        law's hold at the measured pose: no jump to a stale reference)."""
        out, self._handback = self._handback, False
        return out

    def command(self, state: ArmState, torque_limit_nm: FloatArray) -> ControlCommand | None:
        """The fold (or relief move) and then the hold of its end, or ``None`` where the
        law is in charge (normal, latched)."""
        if self.mode is J2Mode.NORMAL:
            self._standby_step(state)
            return None
        if self.mode not in (J2Mode.FOLD, J2Mode.RELIEF):
            return None
        gains = FOLD_GAINS if self.mode is J2Mode.FOLD else RELIEF_GAINS
        if self._search is not None:
            if self._memory is None or self._memory.route is not None:
                self._memory = start_park(state)
                self._hold_q = np.array(state.q_rad, dtype=np.float64)
            # In slices that keep the period; the arm holds meanwhile.
            if not self._search.run(FOLD_SEARCH_WORK):
                return self._hold(state, gains, torque_limit_nm)
            search, self._search = self._search, None
            if not self._searched(search, state):
                return None
        if self._future is not None:
            if not self._future.done():
                if self._memory is None or self._memory.route is not None:
                    self._memory = start_park(state)
                    self._hold_q = np.array(state.q_rad, dtype=np.float64)
                return self._hold(state, gains, torque_limit_nm)
            future, self._future = self._future, None
            path = None if future.cancelled() or future.exception() else future.result()
            if path is None:
                self._no_path = True
                self._reset(handback=True)
                return None
            self._memory = start_route(state, path, gains)
        if self._memory is None:
            if self._goal is not None and self._goal.motion_rad > 0.0:
                path = fold_path(state.q_rad, self._goal, self.params)
                self._memory = start_route(state, path, gains)
            else:
                self._memory = start_park(state)
                self._hold_q = np.array(state.q_rad, dtype=np.float64)
        command, arrived = self._step(state, gains, torque_limit_nm)
        if arrived and not self._arrived:
            self._arrived = True
            log.info("joint 2 %s: arrived at q=%s", self.mode.value, np.round(state.q_rad, 3))
            if self.mode is J2Mode.RELIEF:
                # Both servos still work: the law holds the relief pose from here.
                self._reset(handback=True)
            elif self._goal is not None and self._goal.load_nm > self.hold_nm - LOAD_MARGIN_NM:
                # Under the peak now; from here, a second fold to what it holds for good.
                self._second_stage(state)
            if self.mode is J2Mode.FOLD and self._arrived:
                self._folded_notice = True
        return command

    def _step(
        self, state: ArmState, gains: ParkGains, torque_limit_nm: FloatArray
    ) -> tuple[ControlCommand, bool]:
        assert self._memory is not None
        limit = np.array(torque_limit_nm, dtype=np.float64)
        if self.live is not None:
            limit[1] = min(limit[1], self.peak_nm)
        q_goal = self._hold_q if self._hold_q is not None else np.asarray(state.q_rad)
        command, memory, arrived = park_step(
            self.arm, self._data, state, q_goal, gains, self._memory, limit
        )
        self._memory = memory
        return command, arrived

    def _hold(
        self, state: ArmState, gains: ParkGains, torque_limit_nm: FloatArray
    ) -> ControlCommand:
        return self._step(state, gains, torque_limit_nm)[0]

    def _searched(self, search: FoldSearch, state: ArmState) -> bool:
        """A search is done: act on it. False: the module gave the arm back to the law."""
        purpose, self._search_for = self._search_for, ""
        goal = search.best
        q = np.asarray(state.q_rad, dtype=np.float64)
        if purpose == "loss" and goal is None and self._load_at_loss > self.peak_nm:
            # Joint 2 is short and no fold keeps every guard: it falls unless the load
            # comes down, so the last resort, still collision-checked and under the
            # peak: the tool may dip 10 cm on the way, a start that adds to joint 2's
            # load starts slowly.
            self._start_search("loss_last_resort", q)
            return True
        if purpose.startswith("loss"):
            self.fold_found = {
                "last_resort": purpose == "loss_last_resort",
                "t_s": round(state.t_s, 3),
                "visited": search.visited,
                "sag_rad": round(float(abs(q[1] - search.q0[1])), 3),
                "goal": None
                if goal is None
                else {
                    "motion_rad": round(goal.motion_rad, 3),
                    "load_nm": round(goal.load_nm, 2),
                    "load_from_nm": round(goal.load_from_nm, 2),
                    "accel_rad_s2": round(goal.accel_rad_s2, 1),
                },
            }
            self._goal = goal
            self._memory = None
            self._arrived = goal is None
            self._search_done_notice = True
            return True
        if purpose == "second":
            if goal is None or goal.motion_rad == 0.0:
                self._arrived = True
                self._folded_notice = True
                return True
            log.info("joint 2 on one servo: second fold to %.1f N·m", goal.load_nm)
            self._goal = goal
            self._memory = start_route(state, fold_path(q, goal, self.params), FOLD_GAINS)
            return True
        # An early warning's move.
        if goal is not None and purpose == "relief":
            self._goal = goal
            self._memory = None
            self._queued = J2Notice(
                message=f"A J2 servo warms toward 80 °C ({self._hot_c:.0f} °C): the approach "
                f"is stopped and the arm moves J3 and J5 ({goal.motion_rad:.2f} rad, "
                "collision-checked) to a pose one servo can hold (joint 2's load "
                f"{self._relief_load:.1f} → {goal.load_nm:.1f} N·m), and holds there while the "
                "pair cools; then send the setpoint again or park.",
                critical=False,
            )
            return True
        if goal is None and purpose == "relief" and self.planner is not None:
            # No straight fold is clear: a pose that is, and the planner finds the way.
            self._start_search("relief_planned", q, straight=False)
            return True
        if goal is not None and self.planner is not None:
            self._goal = goal
            self._future = self.planner.submit_move(q, goal.q_rad)
            self._queued = J2Notice(
                message=f"A J2 servo warms toward 80 °C ({self._hot_c:.0f} °C): the approach "
                "is stopped; the arm holds while the planner finds a collision-free path to "
                f"a pose one servo can hold (joint 2's load {self._relief_load:.1f} → "
                f"{goal.load_nm:.1f} N·m).",
                critical=False,
            )
            return True
        load = self._relief_load
        self._reset(handback=True)
        self._queued = self._relief_none(load)
        return False

    def _second_stage(self, state: ArmState) -> None:
        """Under the peak now: search (in slices) a second fold to the holding value."""
        q = np.asarray(state.q_rad, dtype=np.float64)
        self._arrived = False
        self._start_search("second", q)
