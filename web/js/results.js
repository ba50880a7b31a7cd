// Results per policy: the judge's verdicts of this console's scans, the blinded ratings and the
// comfort questionnaires (the server's plot).
import { api } from "./api.js";
import { drawBars } from "./chart.js";
import { t } from "./i18n.js";
import { showScreen } from "./ui.js";

const $ = (id) => document.getElementById(id);
const spread = (d) => (d.mean === null ? "–" : `${d.mean.toFixed(2)} ± ${(d.sd ?? 0).toFixed(2)}`);

function rows(tbody, entries) {
  tbody.replaceChildren(...(entries.length ? entries : [[t("results.none")]]).map((cells) => {
    const row = document.createElement("tr");
    cells.forEach((value, k) => {
      const cell = document.createElement(k === 0 ? "th" : "td");
      if (k === 0) cell.scope = "row";
      cell.textContent = value;
      row.append(cell);
    });
    return row;
  }));
}

export async function showResults() {
  showScreen("results");
  const [automatic, ratings] = await Promise.all([
    api("GET", "/results").catch(() => null),
    api("GET", "/ratings/summary"),
  ]);
  $("results-table").closest("section").hidden = automatic === null; // the rater sees only the ratings
  if (automatic) {
    const policies = Object.entries(automatic.policies);
    // An aborted scan (the clinician's abort, the robot's stop) is nobody's failure: the rate is over the others.
    rows($("results-table").tBodies[0], policies.map(([name, r]) => [name, String(r.scans), String(r.aborted),
      r.success_rate === null ? "–" : `${(100 * r.success_rate).toFixed(0)} % (${r.successes}/${r.scans - r.aborted})`,
      spread(r.clear_and_centred_fraction), spread(r.max_fz_n)]));
    drawBars($("results-success"), policies.map(([name]) => name), policies.map(([, r]) => r.success_rate ?? 0),
             { format: (v) => `${(100 * v).toFixed(0)} %` });
  }
  rows($("ratings-table").tBodies[0], Object.entries(ratings.policies).map(([name, d]) => [name, spread(d), String(d.n)]));
  const plot = $("questionnaire-plot");
  const readsQuestionnaires = automatic !== null && ["clinician", "integration"].includes(document.body.dataset.role);
  $("results-questionnaires").hidden = !readsQuestionnaires;
  if (readsQuestionnaires) plot.src = `/api/v1/questionnaires/summary?format=png&ts=${Date.now()}`;
}
