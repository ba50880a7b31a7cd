// After a scan: its summary and the judge's verdict, and the comfort questionnaire (the
// server's FHIR Questionnaire, answered as a QuestionnaireResponse).
import { api, ApiError } from "./api.js";
import { t } from "./i18n.js";
import { scanIdentity, showScreen } from "./ui.js";

const $ = (id) => document.getElementById(id);
const FHIR = "application/fhir+json";
const SUMMARY = ["state", "end_reason", "sim_time_s", "max_fz_n"]; // of the scan and its live metrics
let current = null; // {scan, questionnaire, items: [linkId]}

export async function showAfter(scanId) {
  showScreen("after");
  $("questionnaire-done").textContent = "";
  $("questionnaire-error").textContent = "";
  const [scan, questionnaire] = await Promise.all([
    api("GET", `/scans/${encodeURIComponent(scanId)}`),
    api("GET", "/fhir/Questionnaire/ultradp-comfort"),
  ]);
  current = { scan, questionnaire };
  $("after-identity").textContent = scanIdentity(scan);
  showSummary(scan);
  $("questions").replaceChildren(...questionnaire.item.map(question));
  const form = $("questionnaire");
  form.hidden = false;
  form.onsubmit = submit;
}

function showSummary(scan) {
  const verdict = scan.verdict;
  $("verdict").textContent = verdict
    ? `${t("after.verdict")}: ${t(verdict.success ? "after.success" : verdict.aborted ? "after.aborted"
      : verdict.failure ? "after.failure" : "after.neither")}`
    : "";
  const values = { ...(scan.metrics || {}), state: scan.state, end_reason: scan.end_reason };
  const rows = [];
  for (const name of SUMMARY) rows.push([name, values[name]]);
  if (verdict) rows.push(["clear_and_centred_fraction", verdict.clear_and_centred_fraction], ["stop_offset_m", verdict.stop_offset_m]);
  $("summary").replaceChildren(...rows.flatMap(([name, value]) => {
    const dt = document.createElement("dt");
    dt.textContent = t(`metric.${name}`);
    const dd = document.createElement("dd");
    dd.textContent = value ?? "–";
    dd.dataset.metric = name;
    return [dt, dd];
  }));
}

function bounds(item) {
  const of = (suffix) => item.extension?.find((e) => e.url.endsWith(suffix))?.valueInteger;
  return [of("minValue"), of("maxValue")];
}

/** One question: integers as a group of radio buttons (low … high), text as a text area. */
function question(item) {
  const error = document.createElement("p");
  error.className = "field-error";
  error.id = `q-${item.linkId}-error`;
  if (item.type === "integer") {
    const set = document.createElement("fieldset");
    set.className = "scale";
    set.dataset.link = item.linkId;
    set.setAttribute("aria-describedby", error.id);
    const legend = document.createElement("legend");
    legend.textContent = item.text;
    set.append(legend);
    const [low, high] = bounds(item);
    for (let v = low; v <= high; v += 1) {
      const label = document.createElement("label");
      const input = document.createElement("input");
      Object.assign(input, { type: "radio", name: item.linkId, value: String(v), required: !!item.required });
      label.append(input, ` ${v}`);
      set.append(label);
    }
    set.append(error);
    return set;
  }
  const wrap = document.createElement("div");
  wrap.className = "field";
  wrap.dataset.link = item.linkId;
  const label = document.createElement("label");
  label.htmlFor = `q-${item.linkId}`;
  label.textContent = item.text;
  const area = document.createElement("textarea");
  Object.assign(area, { id: `q-${item.linkId}`, name: item.linkId, rows: 3 });
  area.setAttribute("aria-describedby", error.id);
  wrap.append(label, area, error);
  return wrap;
}

async function submit(event) {
  event.preventDefault();
  const form = $("questionnaire");
  const { scan, questionnaire } = current;
  const items = [];
  for (const item of questionnaire.item) {
    if (item.type === "integer") {
      const checked = form.querySelector(`input[name="${item.linkId}"]:checked`);
      items.push({ linkId: item.linkId, answer: checked ? [{ valueInteger: Number(checked.value) }] : [] });
    } else {
      const text = form.elements[item.linkId].value.trim();
      if (text) items.push({ linkId: item.linkId, answer: [{ valueString: text }] });
    }
  }
  const resource = {
    resourceType: "QuestionnaireResponse", status: "completed", questionnaire: questionnaire.url,
    partOf: [{ reference: `Procedure/${scan.id}` }], subject: { reference: `Patient/${scan.subject_id}` },
    authored: new Date().toISOString(), item: items,
  };
  for (const el of form.querySelectorAll(".field-error")) el.textContent = "";
  try {
    await api("POST", "/fhir/QuestionnaireResponse", { body: resource, type: FHIR, headers: { Accept: FHIR } });
    form.hidden = true;
    $("questionnaire-done").textContent = t("after.thanks");
  } catch (error) {
    if (!(error instanceof ApiError)) throw error;
    let marked = false;
    for (const [expression, message] of Object.entries(error.fields)) {
      const index = /item\[(\d+)\]/.exec(expression);
      const link = index ? items[Number(index[1])]?.linkId : null;
      const target = link && document.getElementById(`q-${link}-error`);
      if (target) {
        target.textContent = message;
        marked = true;
      }
    }
    $("questionnaire-error").textContent = marked ? t("after.refused") : error.message;
  }
}
