// The scan screen: pick a subject (or create one) and a policy, start, watch and abort.
import { api, ApiError } from "./api.js";
import { drawChart } from "./chart.js";
import { t } from "./i18n.js";
import { listenForAbortKey, scanIdentity, showScreen, toast } from "./ui.js";

const $ = (id) => document.getElementById(id);
const ACTIVE = ["queued", "running", "retracting"];
const CHART_SECONDS = 10;
const STALE_AFTER_MS = 1500;
const HEARTBEAT_MS = 2000;
const ROBOT_POLL_MS = 1000; // how often the page asks what the robot does (GET /robot)
const HOLDS_SUMMARY_S = 5; // holds are summed up politely at most this often; a retract is announced at once
const HEARTBEAT_TIMEOUT_S = 10; // the server aborts a scan whose page stops sending heartbeats
const SUBJECT_FIELDS = [
  ["id", "text"], ["sex", "select"], ["age_years", "number"], ["bmi", "number"], ["neck_length_m", "number"],
  ["neck_circumference_m", "number"], ["cca_diameter_m", "number"], ["cca_depth_m", "number"],
  ["lateral_offset_m", "number"], ["bifurcation_height_m", "number"], ["tissue_stiffness_n_per_m", "number"],
];

export class ScanScreen {
  constructor(role) {
    this.role = role;
    this.canStart = ["clinician", "integration"].includes(role);
    this.active = null; // {id, state}
    this.startedHere = new Set();
    this.trace = [];
    this.lastFrameAt = 0;
    this.streamOpen = false;
    this.loaded = false;
    this.robot = null; // the latest GET /robot answer; null while unknown
    this.starting = false;
    this.subjectsCall = 0; // loadSubjects calls made; only the latest one's answer is shown
    this.timers = [setInterval(() => this.checkStale(), 500), setInterval(() => this.heartbeat(), HEARTBEAT_MS),
                   setInterval(() => this.pollRobot(), ROBOT_POLL_MS)];
    $("scan-form").addEventListener("submit", (event) => this.start(event));
    $("new-subject").addEventListener("click", () => this.toggleSubjectForm());
    $("subject-cancel").addEventListener("click", () => this.toggleSubjectForm(false));
    $("subject-form").addEventListener("submit", (event) => this.createSubject(event));
  }

  stop() {
    this.timers.forEach(clearInterval);
  }

  handlers() {
    return {
      onEvent: (event) => this.onEvent(event),
      onFrame: (frame) => this.onFrame(frame),
      onStatus: (status) => this.onStatus(status),
    };
  }

  async show() {
    showScreen("scan");
    $("watch-only").hidden = this.canStart;
    this.updateForm();
    this.pollRobot();
    $("new-subject").hidden = this.role !== "clinician";
    if (!this.loaded) {
      this.loaded = true;
      await Promise.all([this.loadSubjects(), this.loadPolicies()]);
      const frame = $("view3d");
      frame.addEventListener("load", () => {
        try {
          listenForAbortKey(frame.contentWindow, () => this.abort()); // same origin: Esc aborts from inside the 3D view too
        } catch (error) {
          console.warn("3D view not reachable for the abort key", error);
        }
      });
      frame.src = "/api/v1/view/";
    }
  }

  /** Fill the subject list, keeping the choice (``select``: a subject just created). Only the
   * latest call's answer is shown: an earlier one answered late would list the subjects of before. */
  async loadSubjects(select = null) {
    if (select) this.subjectChoice = select;
    const call = ++this.subjectsCall;
    const { items } = await api("GET", "/subjects");
    if (call !== this.subjectsCall) return;
    const el = $("subject");
    const ids = items.map((s) => s.id);
    const keep = [this.subjectChoice, el.value, "default"].find((id) => id && ids.includes(id));
    el.replaceChildren(...ids.map((id) => new Option(id, id)));
    el.value = keep || ids[0];
  }

  async loadPolicies() {
    const { default: preferred, items } = await api("GET", "/policies");
    const usable = items.filter((p) => p.kind !== "learned" || p.available);
    $("policy").replaceChildren(...usable.map((p) => new Option(p.name, p.name)));
    // the server's default policy (the product's), else the first one usable
    $("policy").value = usable.some((p) => p.name === preferred) ? preferred : usable[0]?.name;
  }

  async start(event) {
    event.preventDefault();
    $("start-error").textContent = "";
    const button = $("start");
    this.starting = true;
    this.updateForm();
    button.textContent = t("scan.starting");
    try {
      const body = { subject: $("subject").value, policy: $("policy").value,
                     options: { heartbeat_timeout_s: HEARTBEAT_TIMEOUT_S } };
      const scan = await api("POST", "/scans", { body, headers: { "Idempotency-Key": crypto.randomUUID() } });
      this.startedHere.add(scan.id);
      if (this.active?.id !== scan.id) this.setActive(scan.id, scan.state); // its events may have come first
    } catch (error) {
      $("start-error").textContent = error.message;
    } finally {
      button.textContent = t("scan.start");
      await this.pollRobot(); // Start stays disabled until the robot is known to be free again
      this.starting = false;
      this.updateForm();
    }
  }

  /** Ask the server what the robot does; the form follows. */
  async pollRobot() {
    try {
      this.robot = await api("GET", "/robot");
      this.robotError = null;
    } catch (error) {
      this.robot = null;
      this.robotError = error.message;
    }
    this.updateForm();
  }

  /** The robot is busy while it runs or has queued a scan, is latched stopped, or its state is
   * unknown: the setup form (subject, policy, Start) is locked then, so the screen never shows one
   * subject chosen while another is scanned. */
  updateForm() {
    const robot = this.robot;
    const busy = this.starting || !robot || robot.stopped || robot.current_scan !== null || robot.queued > 0;
    for (const el of $("scan-form").querySelectorAll("select, button")) el.disabled = !this.canStart || busy;
    let text;
    if (!robot) text = t("robot.unknown", { detail: this.robotError || "…" });
    else if (robot.stopped) text = t("robot.stopped");
    else if (robot.current_scan) text = t("robot.busy", { scan: robot.current_scan });
    else text = t("robot.idle");
    if (robot && robot.queued > 0) text += ` ${t("robot.queued", { count: robot.queued })}`;
    const el = $("robot-state");
    if (el.textContent !== text) el.textContent = text;
  }

  /** Follow the newest scan that is still queued, running or retracting (after a reload). */
  async findActive() {
    const { items } = await api("GET", "/scans?limit=20");
    const running = items.find((s) => ACTIVE.includes(s.state));
    if (running) this.setActive(running.id, running.state);
  }

  setActive(id, state) {
    if (this.active?.id !== id) {
      this.trace = [];
      $("events").replaceChildren();
      $("us-image").removeAttribute("src");
      $("camera-image").removeAttribute("src");
    }
    if (this.active?.id !== id) $("live-identity").textContent = "";
    this.active = { id, state };
    this.lastFrameAt = performance.now();
    this.showState(state);
    this.showIdentity(id);
  }

  /** Subject, policy and start time of the followed scan, above its live images. */
  async showIdentity(id) {
    try {
      const scan = await api("GET", `/scans/${encodeURIComponent(id)}`);
      if (this.active?.id === id) $("live-identity").textContent = scanIdentity(scan);
    } catch (error) {
      console.warn("scan identity", error.message);
    }
  }

  showState(state, reason = null) {
    const live = $("live-state");
    live.removeAttribute("data-text");
    live.textContent = reason ? t("scan.ended", { state, reason }) : state;
    live.dataset.state = state;
    if (!ACTIVE.includes(state) && this.active && this.startedHere.has(this.active.id) && this.role !== "operator") {
      const link = document.createElement("a");
      link.href = `#/after/${encodeURIComponent(this.active.id)}`;
      link.id = "after-link";
      link.textContent = t("after.title");
      live.append(" ", link);
    }
  }

  /** Abort whatever the robot does (``POST /robot/abort``), not what this page believes it does:
   * the running scan retracts and every queued scan is cancelled. Should that call fail, the robot
   * is stopped (latched) instead. */
  async abort() {
    try {
      const result = await api("POST", "/robot/abort");
      const said = [];
      if (result.aborted) said.push(t("abort.sent", { id: result.aborted }));
      if (result.cancelled.length) said.push(t("abort.cancelled", { count: result.cancelled.length }));
      toast(said.length ? said.join(" · ") : t("abort.none"));
      this.robot = result;
    } catch (error) {
      try {
        this.robot = await api("POST", "/robot/stop");
        toast(t("abort.latched", { detail: error.message }));
      } catch (stopError) {
        toast(t("error.generic", { detail: stopError.message }));
      }
    }
    this.updateForm();
  }

  async heartbeat() {
    const scan = this.active;
    if (!scan || !ACTIVE.includes(scan.state) || !this.startedHere.has(scan.id)) return;
    try {
      await api("POST", `/scans/${encodeURIComponent(scan.id)}/heartbeat`);
    } catch (error) {
      if (error.status !== 409) console.warn("heartbeat", error.message);
    }
  }

  onEvent(event) {
    if (event.kind === "state") {
      if (!this.active || this.active.id === event.scan_id || (event.state === "running" && !ACTIVE.includes(this.active.state))) {
        if (this.active?.id !== event.scan_id) this.setActive(event.scan_id, event.state);
        else if (event.state === "running") this.showIdentity(event.scan_id); // its start time is known now
        this.active.state = event.state;
        this.showState(event.state, event.end_reason);
      }
    } else if (event.kind === "safety" && event.scan_id === this.active?.id) {
      const e = event.event;
      const severity = e.response === "retract" ? "serious" : "caution";
      const text = t("scan.event", { severity: t(`severity.${severity}`), t: Number(e.t).toFixed(2), kind: e.kind,
                                     response: e.response });
      const item = document.createElement("li");
      item.textContent = text;
      item.dataset.severity = severity;
      $("events").append(item);
      if (severity === "serious") $("safety-announcer").textContent = text; // read out by screen readers at once
      else this.summariseHold(e.kind);
    }
  }

  /** Holds (a lag, a dry stream, a refused chunk) can come many a second: screen readers hear a
   * polite count at most every HOLDS_SUMMARY_S, not each one assertively. */
  summariseHold(kind) {
    this.holds = this.holds || { count: 0, kind: null, timer: null };
    this.holds.count += 1;
    this.holds.kind = kind;
    if (this.holds.timer) return;
    this.holds.timer = setTimeout(() => {
      $("safety-status").textContent = t("scan.holds", { count: this.holds.count, seconds: HOLDS_SUMMARY_S,
                                                         kind: this.holds.kind });
      this.holds = { count: 0, kind: null, timer: null };
    }, HOLDS_SUMMARY_S * 1000);
  }

  onFrame(frame) {
    if (!this.active || frame.scan_id !== this.active.id) {
      if (this.active && ACTIVE.includes(this.active.state)) return;
      this.setActive(frame.scan_id, frame.state);
    }
    this.lastFrameAt = performance.now();
    if (frame.state !== this.active.state && ACTIVE.includes(this.active.state)) {
      this.active.state = frame.state; // frames are newer than a state the page may have missed
      this.showState(frame.state);
    }
    $("us-image").src = `data:image/jpeg;base64,${frame.ultrasound_jpeg}`;
    $("camera-image").src = `data:image/jpeg;base64,${frame.camera_jpeg}`;
    $("us-image").dataset.t = frame.t;
    this.markColumn(frame.artery_column);
    $("live-time").textContent = `${frame.t.toFixed(1)} s`;
    $("live-force").textContent = frame.fz_n === null ? "–" : `${frame.fz_n.toFixed(2)} N`;
    $("live-progress").value = frame.progress;
    const nan = (v) => (v === null || v === undefined ? NaN : v);
    const [tx, ty] = frame.torque_nm || [NaN, NaN];
    const [px, py] = frame.torque_predicted_nm || [NaN, NaN];
    this.trace.push([frame.t, nan(frame.fz_n), nan(frame.fz_desired_n), nan(tx), nan(px), nan(ty), nan(py)]);
    while (this.trace.length && this.trace[0][0] < frame.t - CHART_SECONDS) this.trace.shift();
    drawTraces($("force-chart"), $("torque-chart"), this.trace);
    this.checkStale();
  }

  markColumn(column) {
    const canvas = $("us-marker");
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (column === null || column === undefined) return;
    ctx.fillStyle = "rgba(220, 30, 30, 0.9)";
    ctx.fillRect(Math.round(column) - 1, 0, 2, canvas.height);
  }

  onStatus(status) {
    this.streamOpen = status === "open";
    if (this.streamOpen && this.active) {
      this.lastFrameAt = performance.now();
      api("GET", `/scans/${encodeURIComponent(this.active.id)}`)
        .then((scan) => {
          this.active.state = scan.state;
          this.showState(scan.state, ACTIVE.includes(scan.state) ? null : scan.end_reason);
        })
        .catch(() => {});
    }
    this.checkStale();
  }

  checkStale() {
    const banner = $("stale");
    const running = this.active && ["running", "retracting"].includes(this.active.state);
    const age = performance.now() - this.lastFrameAt;
    let text = "";
    if (this.streamOpen === false && this.active) text = t("scan.disconnected");
    else if (running && age > STALE_AFTER_MS) text = t("scan.stale", { seconds: (age / 1000).toFixed(1) });
    banner.hidden = !text;
    if (banner.textContent !== text) banner.textContent = text;
  }

  // ---------------------------------------------------------------- new subject
  async toggleSubjectForm(open = $("subject-form").hidden) {
    const form = $("subject-form");
    form.hidden = !open;
    $("new-subject").setAttribute("aria-expanded", String(open));
    if (!open) return;
    this.baseSubject = await api("GET", "/subjects/default");
    const fields = SUBJECT_FIELDS.map(([name, kind]) => subjectField(name, kind, this.baseSubject[name]));
    $("subject-fields").replaceChildren(...fields);
    $("subject-error").textContent = "";
    form.querySelector("input").focus();
  }

  async createSubject(event) {
    event.preventDefault();
    const form = $("subject-form");
    const document_ = { ...this.baseSubject };
    for (const [name, kind] of SUBJECT_FIELDS) {
      const input = form.elements[name];
      document_[name] = kind === "number" && input.value.trim() !== "" && !Number.isNaN(Number(input.value))
        ? Number(input.value) : input.value;
      showFieldError(name, "");
    }
    $("subject-error").textContent = "";
    try {
      const created = await api("POST", "/subjects", { body: document_ });
      toast(t("subject.created", { id: created.id }));
      form.hidden = true;
      $("new-subject").setAttribute("aria-expanded", "false");
      await this.loadSubjects(created.id);
    } catch (error) {
      if (!(error instanceof ApiError)) throw error;
      let first = null;
      for (const [field, message] of Object.entries(error.fields)) {
        const name = field.replace(/^body\./, "").split(".")[0];
        if (showFieldError(name, message)) first = first || name;
      }
      $("subject-error").textContent = first ? t("subject.invalid") : error.message;
      if (first) form.elements[first].focus();
    }
  }
}

function subjectField(name, kind, value) {
  const wrap = document.createElement("div");
  wrap.className = "field";
  const label = document.createElement("label");
  label.htmlFor = `subject-${name}`;
  label.textContent = t(`subject.${name}`);
  let input;
  if (kind === "select") {
    input = document.createElement("select");
    input.append(new Option(t("subject.female"), "female"), new Option(t("subject.male"), "male"));
  } else {
    input = document.createElement("input");
    input.type = "text"; // the server validates every value and names the field it refuses
    input.inputMode = kind === "number" ? "decimal" : "text";
  }
  input.id = `subject-${name}`;
  input.name = name;
  input.value = name === "id" ? "" : value ?? "";
  input.setAttribute("aria-describedby", `subject-${name}-error`);
  const error = document.createElement("p");
  error.id = `subject-${name}-error`;
  error.className = "field-error";
  wrap.append(label, input, error);
  return wrap;
}

/** The server's message under the field (and the field marked invalid); false if no such field. */
function showFieldError(name, message) {
  const input = document.getElementById(`subject-${name}`);
  if (!input) return false;
  document.getElementById(`subject-${name}-error`).textContent = message;
  if (message) input.setAttribute("aria-invalid", "true");
  else input.removeAttribute("aria-invalid");
  return true;
}

/** F_z measured/desired and τ_x, τ_y measured/predicted from rows [t, fz, fzd, tx, px, ty, py]. */
export function drawTraces(forceCanvas, torqueCanvas, rows, cursor = null) {
  const column = (k) => rows.map((r) => r[k]);
  const times = column(0);
  drawChart(forceCanvas, times, [
    { label: t("legend.measured"), values: column(1) },
    { label: t("legend.desired"), values: column(2), dashed: true },
  ], { cursor });
  drawChart(torqueCanvas, times, [
    { label: `τx ${t("legend.measured")}`, values: column(3) },
    { label: `τy ${t("legend.measured")}`, values: column(5) },
    { label: `τx ${t("legend.predicted")}`, values: column(4), dashed: true },
    { label: `τy ${t("legend.predicted")}`, values: column(6), dashed: true },
  ], { cursor });
}
