// A job's server-sent events read with fetch() (vendored @microsoft/fetch-event-source), so the key goes in
// the X-API-Key header (EventSource cannot send headers; the key never goes in a URL). It resumes with
// Last-Event-ID after a dropped connection (every 2 s, MAX_RETRIES times in a row at most) and stops after
// `done`, on a 4xx, when the retries run out, or when `signal` aborts.
import { fetchEventSource } from "/static/vendor/fetch-event-source/index.js";
import { API, authHeaders, errorOf } from "./api.js";

class Fatal extends Error {}
const MAX_RETRIES = 15;

export function followJob(jobId, { onFrame, onProgress, onDone, onError, signal }) {
  let done = false, retries = 0;
  return fetchEventSource(`${API}/jobs/${encodeURIComponent(jobId)}/events`, {
    headers: authHeaders(),
    signal,
    openWhenHidden: true,
    async onopen(response) {
      if (response.ok && (response.headers.get("content-type") || "").startsWith("text/event-stream")) {
        retries = 0;
        return;
      }
      const err = await errorOf(response);
      if (response.status >= 400 && response.status < 500) throw new Fatal(err.message);
      throw err;  // 5xx: retried
    },
    onmessage(ev) {
      if (!ev.data) return;
      const data = JSON.parse(ev.data);
      if (ev.event === "frame") onFrame?.(data);
      else if (ev.event === "progress") onProgress?.(data);
      else if (ev.event === "done") { done = true; onDone?.(data); }
    },
    onclose() {
      if (!done) throw new Error("the event stream closed early");  // retried from Last-Event-ID
    },
    onerror(err) {
      if (err instanceof Fatal) { onError?.(err); throw err; }
      if (++retries > MAX_RETRIES) {
        const lost = new Fatal("lost the connection to the server: open the job again to follow it");
        onError?.(lost);
        throw lost;
      }
      return 2000;
    },
  }).catch(() => { /* a Fatal error was reported through onError */ });
}
