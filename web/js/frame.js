// The state frame as the page reads it: the one list of the fields it uses, and the
// accessors the modules read them through.
//
// The frame is the server's StateFrame (server/wire.py; its JSON Schema is served at
// GET /api/schema/state). tests/server/test_wire_contract.py parses FRAME_FIELDS and
// EVENT_FIELDS below and checks every path against the exported schemas, and checks that
// every `frame.<key>` a module reads is listed here: a field renamed on the server breaks
// that test rather than this page. Add a path here when a module starts reading it.
//
// Paths are dotted; `[]` steps into a list's items (`servos[].name`).

/** Every state-frame field the page reads. */
export const FRAME_FIELDS = [
  "type",
  "seq",
  "t_s",
  "wall_time",
  "backend",
  "loop",
  "loop.state",
  "loop.reason",
  "loop.cycles",
  "loop.overruns",
  "loop.comm_failures",
  "loop.period_p50_s",
  "loop.period_p99_s",
  "loop.period_max_s",
  "loop.sim_lag_s",
  "stage",
  "transitions",
  "transitions[].stage",
  "transitions[].t_s",
  "transitions[].reason",
  "setpoint",
  "setpoint.id",
  "setpoint.wall",
  "setpoint.u_m",
  "setpoint.v_m",
  "magnet_on",
  "torque_on",
  "resume_blockers",
  "resume_blockers[].servo",
  "resume_blockers[].index",
  "resume_blockers[].reason",
  "resume_blockers[].action",
  "park",
  "park.progress",
  "park.remaining_rad",
  "park.worst_joint",
  "stalled",
  "stalled.t_s",
  "stalled.cause",
  "stalled.detail",
  "planning",
  "planning.setpoint_id",
  "planning.purpose",
  "planning.wall",
  "planning.u_m",
  "planning.v_m",
  "planning.since_s",
  "carriage_m",
  "carriage",
  "carriage.position_m",
  "carriage.target_m",
  "carriage.moving",
  "carriage.awaiting",
  "carriage.parked",
  "joint2",
  "joint2.mode",
  "joint2.lost_servo",
  "joint2.live_servo",
  "joint2.cause",
  "joint2.load_nm",
  "joint2.hold_nm",
  "joint2.peak_nm",
  "joint2.held",
  "joint2.not_held",
  "joint2.action",
  "plan",
  "plan.planner",
  "plan.branch",
  "plan.min_clearance_m",
  "plan.estimated_time_s",
  "plan.transit_duration_s",
  "plan.alternatives",
  "plan.park_path",
  "plan.in_transit",
  "plan.progress",
  "plan.tool_path_world_m",
  "alarms",
  "alarms[].id",
  "alarms[].kind",
  "alarms[].severity",
  "alarms[].source",
  "alarms[].message",
  "alarms[].raised_at_s",
  "alarms[].active",
  "alarms[].acknowledged",
  "alarms[].cleared_at_s",
  "alarms[].count",
  "alarms[].details",
  "alarms[].details.time_to_limit_s",
  "collisions",
  "collisions[].link",
  "collisions[].obstacle",
  "collisions[].depth_m",
  "servos",
  "servos[].name",
  "servos[].temperature_c",
  "servos[].load",
  "servos[].voltage_v",
  "servos[].torque_limit",
  "servos[].errors",
  "q_rad",
  "dq_rad_s",
  "p_ee_world_m",
  "position_error_m",
  "orientation_error_rad",
  "e_p_world_m",
  "within_margin",
  "saturated",
  "torques_nm",
  "torques_nm.spring",
  "torques_nm.damping",
  "torques_nm.gravity",
  "torques_nm.integral",
  "torques_nm.total",
];

/** Loop-event fields the page reads, as `<type>.<field>` (GET /api/schema/events). */
export const EVENT_FIELDS = [
  "recover.type",
  "recover.servo",
  "recover.outcome",
  "recover.reason",
  "rejected.type",
  "rejected.command",
  "rejected.reason",
  "rejected.t_s",
  "rejected.setpoint_id",
  "rejected.kind",
  "plan.type",
  "plan.t_s",
  "plan.outcome",
  "plan.purpose",
  "plan.setpoint_id",
  "plan.wall",
  "plan.u_m",
  "plan.v_m",
  "plan.reason",
  "plan.plan",
];

/** A state frame (not an event, nor a message of another kind). */
export const isStateFrame = (msg) => Boolean(msg) && msg.type === "state";

/** The value at a dotted path of FRAME_FIELDS (no `[]` steps), or `fallback`. */
export function get(frame, path, fallback = undefined) {
  let v = frame;
  for (const key of path.split(".")) {
    if (v === null || v === undefined || typeof v !== "object") return fallback;
    v = v[key];
  }
  return v === undefined ? fallback : v;
}

// One accessor per part of the frame a module reads, with the fallback it needs (an older
// server may lack torque_on / park / stalled / resume_blockers: status.js says what then).

export const seq = (f) => f.seq;
export const loopTime = (f) => f.t_s;
export const wallTime = (f) => f.wall_time;
export const backend = (f) => f.backend;
/** `loop`: state, reason, timing ({} when missing). */
export const loopOf = (f) => f.loop || {};
export const loopState = (f) => loopOf(f).state;
export const loopReason = (f) => loopOf(f).reason;
export const stage = (f) => f.stage || "";
export const transitions = (f) => f.transitions || [];
/** The setpoint pursued, or null. */
export const setpoint = (f) => f.setpoint || null;
export const magnetOn = (f) => Boolean(f.magnet_on);
/** true / false, or undefined from a server that does not send it. */
export const torqueOnField = (f) => f.torque_on;
export const resumeBlockers = (f) => (Array.isArray(f.resume_blockers) ? f.resume_blockers : []);
/** The e-stop park's progress (during estop_parking), or null. */
export const park = (f) => f.park || null;
/** The stall verdict, or null. */
export const stalled = (f) => f.stalled || null;
/** The planner at work for the loop (the arm holds), or null (also from an older server). */
export const planning = (f) => f.planning || null;
/** The global plan of the setpoint pursued (summary, progress, tool path), or null. */
export const plan = (f) => f.plan || null;
/** Where the arm is mounted along the rail [m], or null (no carriage, older server). */
export const carriageM = (f) => (Number.isFinite(f.carriage_m) ? f.carriage_m : null);
/** The carriage drive's state (position while moving, target, parked), or null. */
export const carriage = (f) => f.carriage || null;
/** Joint 2's servo pair in its degraded mode (held / not held / what to do), or null. */
export const joint2 = (f) => f.joint2 || null;
export const alarms = (f) => f.alarms || [];
export const collisions = (f) => f.collisions || [];
/** Servo health in bus order, or null when the tick's bus read failed. */
export const servos = (f) => f.servos || null;
/** Tool point [m], or null while the controller does not run. */
export const toolPoint = (f) => f.p_ee_world_m || null;
export const positionError = (f) => f.position_error_m;
export const orientationError = (f) => f.orientation_error_rad;
export const errorVector = (f) => f.e_p_world_m || null;
export const withinMargin = (f) => f.within_margin === true;
/** Torque by term, per joint [N·m], or null. */
export const torques = (f) => f.torques_nm || null;
/** Measured joint angles J1..J6 [rad], or null (a failed bus read). */
export const jointAngles = (f) => f.q_rad || null;
/** Measured joint speeds J1..J6 [rad/s], or null. */
export const jointSpeeds = (f) => f.dq_rad_s || null;
/** Per joint: the command was clipped at its torque limit, or null (no controller). */
export const saturated = (f) => f.saturated || null;
