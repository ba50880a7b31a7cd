// Pieces of the page every screen uses: switching screens, the status toast, the abort key, who
// a scan is of.
import { t } from "./i18n.js";

const $ = (id) => document.getElementById(id);
const NAV_OF = { after: "scan", replay: "replays", rating: "ratings" }; // a sub-screen's menu entry

/** Show one screen (its section); the others are hidden. */
export function showScreen(name) {
  for (const section of document.querySelectorAll(".screen")) section.hidden = section.id !== `screen-${name}`;
  const current = `#/${NAV_OF[name] || name}`;
  for (const link of document.querySelectorAll("#nav a")) {
    if (link.getAttribute("href") === current) link.setAttribute("aria-current", "page");
    else link.removeAttribute("aria-current");
  }
}

/** A short message in the polite status region. */
export function toast(text) {
  const el = $("toast");
  el.textContent = text;
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => (el.textContent = ""), 6000);
}

/** Esc calls ``abort`` while the Abort button is enabled, whatever has the focus in ``win`` (the
 * page, or the same-origin 3D view's window). */
export function listenForAbortKey(win, abort) {
  win.addEventListener("keydown", (event) => {
    if (event.key === "Escape" && !$("abort").disabled) {
      event.preventDefault();
      abort();
    }
  }, true);
}

/** Who is scanned, with what, since when: shown on the live, after-scan and replay screens. ``scan``
 * has ``subject_id``, ``policy`` and ``started_at`` (ISO 8601 or null while queued). */
export function scanIdentity(scan) {
  const started = scan.started_at ? new Date(scan.started_at).toLocaleString() : t("scan.notStarted");
  return t("scan.identity", { subject: scan.subject_id, policy: scan.policy, started });
}
