// The console's REST API (/api/v1), authorised by the session cookie. Errors are RFC 9457
// problem documents (or FHIR OperationOutcomes) kept whole on the thrown ApiError.

export class ApiError extends Error {
  constructor(status, body) {
    super(body?.detail || body?.issue?.[0]?.diagnostics || `HTTP ${status}`);
    this.status = status;
    this.body = body;
  }

  /** ``{field → message}`` from a problem's ``errors`` or an OperationOutcome's issues. */
  get fields() {
    const out = {};
    for (const e of this.body?.errors || []) out[e.field] = e.message;
    for (const issue of this.body?.issue || []) out[(issue.expression || [""])[0]] = issue.diagnostics;
    return out;
  }
}

let onUnauthorised = () => {};
export function whenUnauthorised(handler) {
  onUnauthorised = handler;
}

/** ``method path`` with a JSON body; returns the parsed JSON (null for 204). */
export async function api(method, path, { body, headers = {}, type = "application/json" } = {}) {
  const init = { method, headers: { Accept: "application/json", ...headers }, credentials: "same-origin" };
  if (body !== undefined) {
    init.body = JSON.stringify(body);
    init.headers["Content-Type"] = type;
  }
  const response = await fetch(`/api/v1${path}`, init);
  const text = await response.text();
  const parsed = text ? JSON.parse(text) : null;
  if (!response.ok) {
    if (response.status === 401 && path !== "/session") onUnauthorised();
    throw new ApiError(response.status, parsed);
  }
  return parsed;
}
