// Replays: past scans (filters, pages) and one scan's replay, where one timeline scrubs the
// ultrasound, the wrist camera, the traces and the 3D view together.
import { api } from "./api.js";
import { t } from "./i18n.js";
import { drawTraces } from "./scan.js";
import { listenForAbortKey, scanIdentity, showScreen } from "./ui.js";

const $ = (id) => document.getElementById(id);
const STATES = ["succeeded", "aborted", "failed", "interrupted", "running", "queued", "retracting"];
const listing = { filters: {}, pageSize: 10, cursors: [null], page: 0, ready: false };
let replay = null; // the open replay: {id, doc, rows, view, playing}

function options(select, values, keep) {
  select.replaceChildren(new Option(t("replays.any"), ""), ...values.map((v) => new Option(v, v)));
  select.value = keep || "";
}

export async function showReplays() {
  stopReplay();
  showScreen("replays");
  if (!listing.ready) {
    listing.ready = true;
    const [policies, subjects] = await Promise.all([api("GET", "/policies"), api("GET", "/subjects")]);
    options($("filter-state"), STATES);
    options($("filter-policy"), policies.items.map((p) => p.name));
    options($("filter-subject"), subjects.items.map((s) => s.id));
    $("replay-filters").addEventListener("submit", (event) => {
      event.preventDefault();
      listing.filters = Object.fromEntries(["state", "policy", "subject"]
        .map((k) => [k, $(`filter-${k}`).value]).filter(([, v]) => v));
      Object.assign(listing, { pageSize: Number($("filter-page-size").value), cursors: [null], page: 0 });
      loadPage();
    });
    $("replays-more").addEventListener("click", () => {
      listing.page += 1;
      loadPage();
    });
    $("replays-first").addEventListener("click", () => {
      listing.page = 0;
      loadPage();
    });
  }
  await loadPage();
}

async function loadPage() {
  const query = new URLSearchParams({ ...listing.filters, limit: String(listing.pageSize) });
  const cursor = listing.cursors[listing.page];
  if (cursor) query.set("cursor", cursor);
  const { items, next_cursor: next } = await api("GET", `/scans?${query}`);
  listing.cursors[listing.page + 1] = next;
  const rows = items.map((scan) => {
    const row = document.createElement("tr");
    for (const value of [new Date(scan.created_at).toLocaleString(), scan.subject_id, scan.policy, scan.state,
                         scan.end_reason || "–"]) {
      const cell = document.createElement("td");
      cell.textContent = value;
      row.append(cell);
    }
    const cell = document.createElement("td");
    if (["succeeded", "aborted", "failed"].includes(scan.state) && scan.started_at) { // a cancelled scan recorded nothing
      const link = document.createElement("a");
      link.href = `#/replays/${encodeURIComponent(scan.id)}`;
      link.textContent = t("replays.open");
      link.setAttribute("aria-label", `${t("replays.open")}: ${scan.subject_id}, ${scan.policy}, ${scan.created_at}`);
      cell.append(link);
    }
    row.append(cell);
    return row;
  });
  $("replay-table").tBodies[0].replaceChildren(...rows);
  $("replay-table").dataset.query = query.toString(); // what the rows show (for tests and bookmarks)
  $("replays-empty").hidden = rows.length > 0;
  $("replays-more").disabled = !next;
  $("replays-first").disabled = listing.page === 0;
  $("replays-page").textContent = t("replays.page", { n: listing.page + 1 });
}

export async function showReplay(scanId) {
  stopReplay();
  showScreen("replay");
  const path = `/scans/${encodeURIComponent(scanId)}`;
  const doc = await api("GET", `${path}/replay`);
  const obs = doc.observations;
  const traceT = doc.traces.t || [];
  const desired = obs.t.map((time) => doc.traces.force_desired_n?.[nearest(traceT, time)] ?? NaN);
  const num = (v) => (v === null || v === undefined ? NaN : v);
  const rows = obs.t.map((time, i) => {
    const w = obs.wrench[i];
    const a = obs.executed[i] || [];
    return [time, num(w[2]), num(desired[i]), num(w[3]), num(a[12]), num(w[4]), num(a[13])];
  });
  replay = { id: scanId, path, doc, rows, view: null, pending: null, inFlight: false, playing: null };
  $("replay-title").textContent = t("replay.title", { id: scanId });
  $("replay-identity").textContent = scanIdentity(doc);
  const slider = $("replay-slider");
  slider.max = String(doc.frames - 1);
  slider.value = "0";
  slider.oninput = () => seek(Number(slider.value));
  $("replay-play").onclick = togglePlay;
  $("replay-video").href = `/api/v1${path}/video`;
  $("replay-dicom").href = `/api/v1${path}/dicom`;
  seek(0);
  try {
    replay.view = await api("POST", "/view/replays", { body: { scan_id: scanId } });
    const frame = $("replay-view3d");
    frame.onload = () => listenForAbortKey(frame.contentWindow, () => $("abort").click());
    frame.src = replay.view.page;
    seekView(replay.doc.observations.t[Number($("replay-slider").value)]);
  } catch (error) {
    console.warn("no 3D replay", error.message);
  }
}

function nearest(sorted, value) {
  let lo = 0;
  let hi = sorted.length - 1;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (sorted[mid] < value) lo = mid + 1;
    else hi = mid;
  }
  return lo;
}

/** Show observation ``index`` everywhere: images, the charts' cursor, the 3D view. */
function seek(index) {
  const { path, doc, rows } = replay;
  const time = doc.observations.t[index];
  $("replay-us").src = `/api/v1${path}/replay/frames/${index}?image=ultrasound`;
  $("replay-camera").src = `/api/v1${path}/replay/frames/${index}?image=camera`;
  $("replay-us").dataset.index = String(index);
  $("replay-time").textContent = t("replay.time", { t: time.toFixed(1), total: doc.observations.t.at(-1).toFixed(1) });
  $("replay-slider").setAttribute("aria-valuetext", $("replay-time").textContent);
  drawTraces($("replay-force"), $("replay-torque"), rows, time);
  seekView(time);
}

/** The 3D view follows the timeline: one request at a time, the latest time wins. */
async function seekView(time) {
  if (!replay?.view) return;
  replay.pending = time;
  if (replay.inFlight) return;
  replay.inFlight = true;
  try {
    while (replay && replay.pending !== null) {
      const next = replay.pending;
      replay.pending = null;
      await api("PUT", `/view/replays/${replay.view.id}/time`, { body: { t: next } });
      $("replay-view3d").dataset.t = String(next);
    }
  } catch (error) {
    console.warn("3D view seek", error.message);
  } finally {
    if (replay) replay.inFlight = false;
  }
}

function togglePlay() {
  const button = $("replay-play");
  if (replay.playing) {
    clearInterval(replay.playing);
    replay.playing = null;
    button.textContent = t("replay.play");
    return;
  }
  button.textContent = t("replay.pause");
  replay.playing = setInterval(() => {
    const slider = $("replay-slider");
    if (Number(slider.value) >= Number(slider.max)) return togglePlay();
    slider.value = String(Number(slider.value) + 1);
    seek(Number(slider.value));
  }, 100);
}

function stopReplay() {
  if (replay?.playing) clearInterval(replay.playing);
  replay = null;
  $("replay-view3d").removeAttribute("src");
}
