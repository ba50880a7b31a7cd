// The console's shell: sign-in and idle sign-out, the role's screens (hash routes), the Abort
// that is always there, and the live stream shared by the screens.
import { api, whenUnauthorised } from "./api.js";
import { applyText, loadStrings, t } from "./i18n.js";
import { showAfter } from "./after.js";
import { showRating, showRatings } from "./ratings.js";
import { showReplay, showReplays } from "./replays.js";
import { showResults } from "./results.js";
import { ScanScreen } from "./scan.js";
import { Telemetry } from "./telemetry.js";
import { listenForAbortKey, showScreen, toast } from "./ui.js";

// The page signs out after the server's idle time without input (GET /session says it); the server ends the
// session itself after that long without a request. ?idle_minutes= may only shorten it (tests).
const SHORTER_IDLE = Number(new URLSearchParams(location.search).get("idle_minutes")) || Infinity;
const $ = (id) => document.getElementById(id);
const session = { role: null, idleMinutes: 15 };
let scanScreen = null;
let telemetry = null;
let idleTimer = null;

const WATCHERS = ["clinician", "operator", "integration"];
const SCREENS = {
  scan: { roles: WATCHERS, show: () => scanScreen.show() },
  after: { roles: ["clinician", "integration"], show: (id) => showAfter(id) },
  replays: { roles: WATCHERS, show: (id) => (id ? showReplay(id) : showReplays()) },
  ratings: { roles: ["rater"], show: (id) => (id ? showRating(id) : showRatings()) },
  results: { roles: ["clinician", "operator", "integration", "admin", "rater"], show: () => showResults() },
};

function landing(role) {
  return { rater: "#/ratings", admin: "#/results" }[role] || "#/scan";
}

async function route() {
  if (!session.role) {
    showScreen("signin");
    $("token").focus();
    return;
  }
  const [, name = "", id = null] = location.hash.split("/");
  const screen = SCREENS[name];
  if (!screen || !screen.roles.includes(session.role)) {
    location.hash = landing(session.role);
    return;
  }
  try {
    await screen.show(id && decodeURIComponent(id));
  } catch (error) {
    toast(t("error.generic", { detail: error.message }));
    console.warn(error);
  }
}

function signedIn(info) {
  session.role = info.role;
  session.idleMinutes = Math.min(info.idle_minutes, SHORTER_IDLE);
  document.body.dataset.role = info.role;
  $("who").textContent = t("who", { role: info.role });
  $("nav").hidden = $("sign-out").hidden = false;
  for (const link of document.querySelectorAll("#nav a")) link.hidden = !link.dataset.roles.split(" ").includes(info.role);
  if (WATCHERS.includes(info.role)) {
    scanScreen = scanScreen || new ScanScreen(info.role);
    telemetry = telemetry || new Telemetry(scanScreen.handlers());
    scanScreen.findActive();
  }
  $("abort").hidden = !WATCHERS.includes(info.role); // the roles that follow scans live
  $("abort").disabled = !WATCHERS.includes(info.role); // always armed: it aborts whatever the robot does
  resetIdle();
}

async function signOut(note = "") {
  clearTimeout(idleTimer);
  try {
    await api("DELETE", "/session");
  } catch {
    /* the session is gone already */
  }
  telemetry?.close();
  telemetry = null;
  scanScreen?.stop();
  scanScreen = null;
  session.role = null;
  delete document.body.dataset.role;
  $("who").textContent = "";
  $("nav").hidden = $("sign-out").hidden = $("abort").hidden = $("abort").disabled = true;
  $("signin-note").textContent = note;
  location.hash = "";
  route();
}

function resetIdle() {
  clearTimeout(idleTimer);
  const minutes = session.idleMinutes;
  if (session.role) idleTimer = setTimeout(() => signOut(t("signin.idle", { minutes })), minutes * 60000);
}

async function start() {
  await loadStrings();
  applyText();
  whenUnauthorised(() => session.role && signOut(t("signin.expired")));
  $("signin-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    $("token-error").textContent = "";
    try {
      const info = await api("POST", "/session", { body: { token: $("token").value.trim() } });
      $("token").value = "";
      $("signin-note").textContent = "";
      signedIn(info);
      location.hash = landing(info.role);
      route();
    } catch (error) {
      $("token-error").textContent = error.fields["body.token"] || error.fields.Authorization || error.message;
    }
  });
  $("sign-out").addEventListener("click", () => signOut());
  $("abort").addEventListener("click", () => scanScreen?.abort());
  listenForAbortKey(window, () => scanScreen?.abort());
  for (const kind of ["pointerdown", "keydown", "wheel"]) window.addEventListener(kind, resetIdle, { passive: true });
  window.addEventListener("hashchange", route);
  try {
    signedIn(await api("GET", "/session"));
  } catch {
    /* not signed in yet */
  }
  route();
}

start();
