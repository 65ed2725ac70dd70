// The HTTP API from the page: the key lives in sessionStorage only and travels in the X-API-Key header,
// never in a URL. Every failure is thrown as ApiError with the gateway's one-line message.
export const API = "/api/v1";
const KEY = "rigfit.apiKey";

export class ApiError extends Error {
  constructor(status, code, message) { super(message); this.status = status; this.code = code; }
}

export const getKey = () => sessionStorage.getItem(KEY) || "";
export const setKey = (key) => sessionStorage.setItem(KEY, key.trim());
export const forgetKey = () => sessionStorage.removeItem(KEY);
export const authHeaders = () => ({ "X-API-Key": getKey() });

export async function errorOf(response) {
  let code = "http_" + response.status, message = `the server answered ${response.status}`;
  try {
    const body = await response.json();
    if (body && body.error) { code = body.error.code || code; message = body.error.message || message; }
  } catch { /* not JSON: keep the status line */ }
  return new ApiError(response.status, code, message);
}

export async function call(path, { method = "GET", body, signal } = {}) {
  if (!getKey()) throw new ApiError(401, "unauthorized", "enter an API key first");
  let response;
  try {
    const url = path.startsWith(API + "/") ? path : API + path;  // preview_url already carries the prefix
    response = await fetch(url, { method, body, signal, headers: authHeaders() });
  } catch (err) {
    if (err.name === "AbortError") throw err;
    throw new ApiError(0, "network", "the gateway does not answer");
  }
  if (!response.ok) throw await errorOf(response);
  return response;
}

export const json = async (path, opts) => (await call(path, opts)).json();

// A blob: URL of an authenticated resource (images, downloads); the caller revokes it when replaced.
export async function blobUrl(path) {
  const blob = await (await call(path)).blob();
  return URL.createObjectURL(blob);
}
