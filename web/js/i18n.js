// User-facing text lives in ../strings/<lang>.json; the code names keys only.
let strings = {};

/** Load the strings of the page's language (falls back to English). */
export async function loadStrings(lang = document.documentElement.lang || "en") {
  const response = await fetch(`strings/${lang}.json`).catch(() => null);
  strings = response && response.ok ? await response.json() : await (await fetch("strings/en.json")).json();
}

/** The text of ``key`` with ``{name}`` placeholders filled from ``vars``. */
export function t(key, vars = {}) {
  const text = strings[key];
  if (text === undefined) {
    console.warn(`missing string ${key}`);
    return key;
  }
  return text.replace(/\{(\w+)\}/g, (_, name) => (name in vars ? String(vars[name]) : `{${name}}`));
}

/** Fill every element under ``root`` that names a key: text, aria-label, title, alt. */
export function applyText(root = document) {
  for (const el of root.querySelectorAll("[data-text]")) el.textContent = t(el.dataset.text);
  for (const el of root.querySelectorAll("[data-label]")) el.setAttribute("aria-label", t(el.dataset.label));
  for (const el of root.querySelectorAll("[data-title]")) el.title = t(el.dataset.title);
  for (const el of root.querySelectorAll("[data-alt]")) el.alt = t(el.dataset.alt);
}
