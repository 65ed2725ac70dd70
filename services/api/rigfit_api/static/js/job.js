// One job on the page: follows its events (progress bar, latest preview, confidence plot), then offers every
// export format for download and plays the GLB export in the 3D view. `open(job, rig)` replaces the job shown.
import { blobUrl, call, json } from "./api.js";
import { followJob } from "./events.js";
import { drawConfidence } from "./plot.js";
import { Viewer } from "./viewer.js";

export const FORMATS = ["json", "fbx", "bvh", "glb", "blend"];
const $ = (id) => document.getElementById(id);

export class JobView {
  constructor({ showError, onEnded, onProgress }) {
    this.showError = showError;
    this.onProgress = onProgress;
    this.onEnded = onEnded;
    this.viewer = null;
    this.abort = null;
    $("job-cancel").addEventListener("click", () => this.cancel());
    $("play").addEventListener("click", () => {
      if (!this.viewer) return;
      const playing = this.viewer.toggle();
      $("play").textContent = playing ? "Pause" : "Play";
      $("viewer-state").textContent = playing ? "playing the fitted animation (looped)" : "paused";
    });
    $("scrub").addEventListener("input", () => this.seek(Number($("scrub").value)));
  }

  // Stops following the job shown (the key was forgotten): its events and requests end.
  stop() {
    this.abort?.abort();
    this.abort = null;
  }

  open(job, rig) {
    this.abort?.abort();
    this.abort = new AbortController();
    this.job = job; this.rig = rig; this.points = new Map(); this.latest = -1; this.framesDone = 0;
    $("job-id").textContent = job.id;
    $("downloads").replaceChildren();
    $("viewer-state").textContent = "the 3D view opens when the job has ended";
    $("play").disabled = true;
    this.scrubber([]);
    this.viewer?.clear();
    this.setPreview(null);
    this.progress({ state: job.state, frames_done: job.frames_done, frames_failed: job.frames_failed,
                    frames_total: job.frames_total, eta_s: job.eta_s });
    followJob(job.id, {
      signal: this.abort.signal,
      onFrame: (f) => this.frame(f),
      onProgress: (p) => this.progress(p),
      onDone: (d) => this.done(d),
      onError: (err) => this.showError(err),
    });
  }

  progress(p) {
    this.total = p.frames_total;
    this.framesDone = p.frames_done;
    const ended = p.frames_done + (p.frames_failed || 0);
    const eta = p.eta_s ? `, about ${Math.round(p.eta_s)} s left` : "";
    $("job-state").textContent = `${p.state}: ${ended} of ${p.frames_total} frames ended` +
      (p.frames_failed ? ` (${p.frames_failed} failed)` : "") + eta;
    $("job-state").dataset.state = p.state;
    $("job-progress").max = p.frames_total || 1;
    $("job-progress").value = ended;
    $("job-cancel").disabled = !["queued", "running"].includes(p.state);
    this.onProgress?.(this.job.id, p);
    drawConfidence($("plot"), this.points, this.total);
  }

  frame(f) {
    this.points.set(f.n, f.state === "done" ? f.confidence : null);
    drawConfidence($("plot"), this.points, this.total);
    if (f.preview_url && f.n >= this.latest) {
      this.latest = f.n;
      this.setPreview(f.preview_url, `frame ${f.n}: target | fit | difference, confidence ${fmt(f.confidence)}`);
    }
  }

  // Swaps in the new preview once it has loaded (no blank between two), unless a later one came meanwhile.
  async setPreview(url, caption = "latest preview") {
    const img = $("preview");
    const token = (this.previewToken = (this.previewToken || 0) + 1);
    const drop = () => { if (img.src) URL.revokeObjectURL(img.src); };
    if (!url) {
      drop(); img.removeAttribute("src"); img.alt = "";
      $("preview-caption").textContent = caption;
      return;
    }
    try {
      const blob = await blobUrl(url);
      if (token !== this.previewToken) { URL.revokeObjectURL(blob); return; }
      drop();
      img.src = blob; img.alt = "latest preview: target | fit | difference";
      $("preview-caption").textContent = caption;
    } catch (err) { this.showError(err); }
  }

  async done(d) {
    $("job-state").dataset.state = d.state;
    $("job-state").textContent = `${d.state}: ${this.framesDone} of ${this.total} frames fitted` +
      (d.error ? ` (${d.error})` : "");
    $("job-cancel").disabled = true;
    this.onEnded?.();
    if (d.state === "deleted" || this.framesDone === 0) {
      $("viewer-state").textContent = "nothing was fitted: no animation to show";
      return;
    }
    this.downloads();
    await this.show3d();
  }

  downloads() {
    const list = $("downloads");
    list.replaceChildren(...FORMATS.map((fmt) => {
      const li = document.createElement("li");
      const a = document.createElement("a");
      a.href = "#"; a.textContent = `${this.job.id}.${fmt}`; a.dataset.format = fmt;
      a.addEventListener("click", (ev) => { ev.preventDefault(); this.download(fmt, a); });
      li.append(a);
      return li;
    }));
  }

  async download(fmt, a) {
    a.dataset.state = "loading";
    try {
      const url = await blobUrl(`/jobs/${this.job.id}/animation?format=${fmt}`);
      const link = document.createElement("a");
      link.href = url; link.download = `${this.job.id}.${fmt}`;
      document.body.append(link); link.click(); link.remove();
      setTimeout(() => URL.revokeObjectURL(url), 60000);
      a.dataset.state = "done";
    } catch (err) {
      a.dataset.state = "failed";
      this.showError(err);
    }
  }

  async show3d() {
    const state = $("viewer-state");
    state.textContent = "exporting the glTF...";
    const job = this.job;  // another job opened while this one loads: drop what arrives for this one
    try {
      const buffer = await (await call(`/jobs/${job.id}/animation?format=glb`)).arrayBuffer();
      if (this.job !== job) return;
      this.viewer ??= new Viewer($("viewer"));
      const reg = this.rig?.registration;
      const clips = await this.viewer.load(buffer, reg?.head_bone, reg?.forward_axis);
      if (this.job !== job) return;
      state.textContent = clips ? `playing the fitted animation (${this.viewer.duration.toFixed(2)} s, looped)`
                                : "the export has no animation";
      $("play").disabled = !clips;
      $("play").textContent = "Pause";
      if (clips) {
        const doc = await json(`/jobs/${job.id}/animation?format=json`);
        if (this.job !== job) return;
        this.fps = doc.fps;
        this.scrubber(doc.frames);
      }
    } catch (err) {
      state.textContent = "the 3D view could not load the export";
      this.showError(err);
    }
  }

  // The frame slider: one step per fitted frame of the document (frame numbers may skip failed ones).
  scrubber(frames) {
    this.frames = frames;
    $("scrub").max = String(Math.max(frames.length - 1, 0));
    $("scrub").value = "0";
    $("scrub").disabled = frames.length < 2;
    $("scrub-frame").textContent = "";
  }

  seek(k) {
    const f = this.frames?.[k];
    if (!f || !this.viewer) return;
    this.viewer.seek((f.frame - this.frames[0].frame) / this.fps);
    $("play").textContent = "Play";
    $("viewer-state").textContent = "paused: drag the slider to step through the frames";
    $("scrub-frame").textContent = `frame ${f.frame} (${f.source}, confidence ${fmt(f.confidence)})`;
    $("scrub-frame").dataset.frame = String(f.frame);
  }

  async cancel() {
    if (!this.job) return;
    $("job-cancel").disabled = true;
    try {
      const job = await json(`/jobs/${this.job.id}/cancel`, { method: "POST" });
      $("job-state").textContent = job.state;
    } catch (err) { this.showError(err); }
  }
}

const fmt = (c) => (typeof c === "number" ? c.toFixed(2) : "n/a");
