"""Contact guard: the vehicle stops pushing its tool into something that does not give.

A jammed tool (a peg's tip on a board's face beside the hole) is, to L1 adaptation, a
disturbance like any other: it estimates the reaction and the compensated command pushes
against it, while the shaped reference keeps advancing into the surface. Together they pushed
a held peg with 15-20 N, past the 18 N the jaws hold, and it slid back through them into the
wrist (``link4 touched peg``: every crash of the learned peg policies, `flyinghand eval`).

The contact is read from the L1 force estimate along the tool axis, pointing back at the
vehicle ("pushback"): in free flight on the same approaches it stays within ±7 N (wind, model
error); a jam raises it past 10 N within 20-100 ms, 0.2-0.6 s before the peg reaches the wrist,
with the reference 1.6-3.2 cm ahead of the EE (a gust pushes back too, but on nothing the
pilot drives the tool into: a contact also needs the reference ``latch_lead_m`` ahead).
Once latched, at the EE's position and tool axis of that moment (the contact point):

- the reference may not advance along the axis past the contact point (sideways and back it
  moves freely, so a pilot can re-aim or withdraw);
- the L1 estimate's pushback component is capped (``hold_push_n``), so the compensation holds
  the tool against the surface with a bounded force instead of winding up against it.

While the pushback stays low (the vehicle is not pressing on anything: the surface gave way,
or it was a gust, not a contact), the limit creeps forward at ``probe_speed`` — a guarded
move: a surface that is there is met again at that speed, with a push the cap bounds, not at
the reference's full speed. The guard lets go when the EE has gone ``release_depth_m`` past the
contact plane (nothing there any more: moved sideways over the hole, the probe lets the tool in
at its speed, then at the pilot's), or when the pilot's goal is behind the plane (it
withdraws). Sideways the tool moves freely all along: the limit is a plane, not a point.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from flyinghand.onboard.controller import Reference
from flyinghand.onboard.l1 import L1Adaptation, pushback
from flyinghand.shared.rotations import Array


@dataclass(frozen=True)
class ContactConfig:
    enabled: bool = False
    """Off unless asked for (``--contact-guard`` on ``flyinghand-onboard``/``sim``/``eval``).
    On by default it latched in free flight through PX4 (``tests/hardware/test_sitl.py``'s
    circle: 1 to 5 latches in 3 of 5 runs, EE error 5-9 cm instead of 0.6-0.8): there the L1
    estimate answers the attitude loop's lag with 10-20 N along the tool axis while the
    reference leads by > 1 cm, the very signature of a jam in the twin, where free flight
    stays within ±7 N. A signal that tells them apart comes first."""
    latch_push_n: float = 10.0
    """Pushback along the tool axis (N) that means the tool is blocked..."""
    latch_dwell_s: float = 0.03
    """...for this long without a break (s): a brush with a hole's rim on the way in is one
    tick over it (scripted peg seed 1: 10.2 N for 10 ms, then the peg slid in), a jam 9-44
    ticks, reached 0.21-0.39 s before the peg reached the wrist (the learned peg crashes).
    Without the dwell the guard latched on that brush and held a good insertion for 2.3 s."""
    latch_lead_m: float = 0.01
    """...while the reference leads the EE along the axis by this much (m): the tool is driven
    forward and does not follow. A gust on a hover pushes back too, with no lead (two false
    latches in nine 60 s tracking runs without this condition)."""
    hold_push_n: float = 6.0
    """Largest pushback the L1 compensation may answer while latched (N): well under the
    ~18 N the jaws hold a peg with, above ``probe_push_n`` so a held contact does not creep."""
    probe_push_n: float = 3.0
    """Below this pushback the limit creeps forward (N)."""
    probe_speed: float = 0.02
    """How fast it creeps (m/s): the speed a surface is met again at."""
    probe_lead_m: float = 0.005
    """The most the creeping limit may lead the EE by (m)."""
    release_depth_m: float = 0.02


@dataclass
class Contact:
    point: Array
    """EE position when the contact latched (world, m)."""
    axis: Array
    """The tool axis then (world, unit)."""
    limit: float = 0.0
    """How far past ``point`` along ``axis`` the reference may go now (m)."""


class ContactGuard:
    def __init__(self, config: ContactConfig = ContactConfig()) -> None:
        self.config = config
        self.contact: Contact | None = None
        self.latches = 0
        """Contacts latched since start (telemetry and tests)."""
        self.blocked_s = 0.0
        """How long the latch condition has held without a break (s)."""

    def reset(self) -> None:
        self.contact = None
        self.blocked_s = 0.0

    def update(
        self,
        dt: float,
        ee_pos: Array,
        ee_R: Array,
        ref_pos: Array,
        goal_pos: Array,
        force_W: Array,
    ) -> Contact | None:
        """Latch, probe or release from this tick's measurements (``ref_pos``: the shaped
        reference before the guard's limit); the contact in force."""
        c = self.config
        if not c.enabled:
            return None
        k = self.contact
        if k is None:
            axis = ee_R[:, 0]
            lead = float((ref_pos - ee_pos) @ axis)
            blocked = pushback(force_W, axis) > c.latch_push_n and lead > c.latch_lead_m
            self.blocked_s = self.blocked_s + dt if blocked else 0.0
            # The tick that completes the dwell counts: 1e-9 absorbs the float sum of dt.
            if self.blocked_s >= c.latch_dwell_s - 1e-9:
                self.contact = Contact(ee_pos.copy(), axis.copy())
                self.latches += 1
            return self.contact
        off = ee_pos - k.point
        depth = float(off @ k.axis)
        if pushback(force_W, k.axis) < c.probe_push_n:
            # Never more than probe_lead_m ahead of the EE: a lead the EE cannot follow is a
            # push (~7 N per cm from the MPC), and it crept the peg back through the jaws.
            k.limit = min(k.limit + c.probe_speed * dt, max(k.limit, depth + c.probe_lead_m))
        withdrawn = float((goal_pos - k.point) @ k.axis) < 0.0
        if depth > c.release_depth_m or withdrawn:
            self.reset()
        return self.contact

    def limit(self, ref: Reference) -> Reference:
        """``ref`` with no advance along the axis past the contact point (no velocity into it)."""
        k = self.contact
        if k is None:
            return ref
        depth = float((ref.ee_pos - k.point) @ k.axis) - k.limit
        vel_in = float(ref.ee_vel @ k.axis)
        if depth <= 0.0 and vel_in <= 0.0:
            return ref
        pos = ref.ee_pos - max(depth, 0.0) * k.axis
        vel = ref.ee_vel - max(vel_in, 0.0) * k.axis
        return replace(ref, ee_pos=pos, ee_vel=vel)

    def apply_cap(self, l1: L1Adaptation) -> None:
        """Bound the L1 estimate's pushback while latched, so its compensation holds, not rams,
        the tool (applied inside its adaptation step, after each update)."""
        k = self.contact
        l1.pushback_cap = None if k is None else (k.axis, self.config.hold_push_n)
