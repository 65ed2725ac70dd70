// The studio page: API key, rig upload and registration, frames and options, the job view, past jobs.
// Everything goes through the public HTTP API (docs/contract.md) with the key from sessionStorage.
import { blobUrl, forgetKey, getKey, json, setKey } from "./api.js";
import { JobView } from "./job.js";

const $ = (id) => document.getElementById(id);
let rig = null;
let frames = [];

function showError(err) {
  const box = $("error");
  box.textContent = err ? String(err.message || err) : "";
  box.hidden = !err;
}

const jobView = new JobView({ showError, onEnded: () => listJobs(), onProgress: updateRow });

// the past-jobs row of the job being followed, kept current from its progress events
function updateRow(jobId, p) {
  const cells = document.querySelector(`#jobs tr[data-job="${jobId}"]`)?.children;
  if (!cells) return;
  cells[1].textContent = p.state;
  cells[2].textContent = framesText(p);
}

const framesText = (j) => `${j.frames_done}/${j.frames_total}` + (j.frames_failed ? ` (${j.frames_failed} failed)` : "");

// -- key ---------------------------------------------------------------------------------------------------
async function useKey() {
  showError(null);
  if (!getKey()) { $("key-state").textContent = "no key"; return; }
  try {
    const rigs = await json("/rigs?limit=100");
    $("key-state").textContent = "key accepted";
    $("key-state").dataset.ok = "true";
    fillRigs(rigs.items);
    await listJobs();
  } catch (err) {
    $("key-state").textContent = "key refused";
    $("key-state").dataset.ok = "false";
    showError(err);
  }
}

$("key-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  setKey($("key").value);
  $("key").value = "";
  useKey();
});
$("key-forget").addEventListener("click", () => {
  forgetKey();
  jobView.stop();
  $("key-state").textContent = "key forgotten";
  delete $("key-state").dataset.ok;
});

// -- rig ---------------------------------------------------------------------------------------------------
function fillRigs(items) {
  const select = $("rig-select");
  select.replaceChildren(new Option("(choose)", ""),
    ...items.map((r) => new Option(`${r.filename} (${r.id.slice(0, 8)})`, r.id)));
  if (rig) select.value = rig.id;
}

async function showRig(r) {
  rig = r;
  const reg = r.registration;
  $("rig-info").hidden = false;
  $("rig-name").textContent = `${r.filename} (armature ${reg.rig.armature})`;
  $("rig-head").textContent = reg.head_bone;
  $("rig-model").textContent = reg.rig_model ? (reg.rig_model.exact ? "exact (method flow)" :
    `not exact: ${reg.rig_model.reason || "error " + reg.rig_model.max_error}`) : "none";
  $("rig-controls").textContent = `${reg.facial_controls.length}: ` +
    reg.facial_controls.map((c) => c.name).join(", ");
  $("rig-keys").textContent = reg.shape_keys.length ? reg.shape_keys.map((k) => `${k.mesh}/${k.name}`).join(", ") : "none";
  const warnings = reg.warnings.length ? reg.warnings : ["none"];
  $("rig-warnings").replaceChildren(...warnings.map((w) => Object.assign(document.createElement("li"), { textContent: w })));
  const img = $("neutral");
  if (img.src) URL.revokeObjectURL(img.src);
  img.src = await blobUrl(`/rigs/${r.id}/neutral.png`);
  $("neutral-link").href = img.src;
  $("neutral-link").download = `${r.filename.replace(/\.[^.]*$/, "")}-neutral.png`;
  $("rig-select").value = r.id;
}

async function uploadRig(file) {
  showError(null);
  const body = new FormData();
  body.append("file", file, file.name);
  $("rig-status").textContent = `registering ${file.name} (the gateway runs Blender: up to a few minutes)...`;
  try {
    const r = await json("/rigs", { method: "POST", body });
    $("rig-status").textContent = `registered ${file.name}`;
    await showRig(r);
    fillRigs((await json("/rigs?limit=100")).items);
  } catch (err) {
    $("rig-status").textContent = `${file.name} was not registered`;
    showError(err);
  }
}

$("rig-select").addEventListener("change", async () => {
  const id = $("rig-select").value;
  if (!id) return;
  try { showError(null); await showRig(await json(`/rigs/${id}`)); } catch (err) { showError(err); }
});

// -- drop zones --------------------------------------------------------------------------------------------
function dropZone(zone, input, take) {
  input.addEventListener("change", () => {
    take([...input.files]);
    input.value = "";  // the next choice replaces this one (and the same file can be chosen again)
  });
  zone.addEventListener("dragover", (ev) => { ev.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (ev) => {
    ev.preventDefault();
    zone.classList.remove("over");
    take([...ev.dataTransfer.files]);
  });
}

dropZone($("rig-drop"), $("rig-file"), (files) => files[0] && uploadRig(files[0]));
dropZone($("frames-drop"), $("frames-file"), (files) => {
  frames = files;
  const mb = files.reduce((s, f) => s + f.size, 0) / 1e6;
  $("frames-status").textContent = files.length ? `${files.length} file(s), ${mb.toFixed(1)} MB: ` +
    files.slice(0, 5).map((f) => f.name).join(", ") + (files.length > 5 ? ", ..." : "") : "";
});

// -- job ---------------------------------------------------------------------------------------------------
function options() {
  const out = {
    smoothing: Number($("opt-smoothing").value || 0),
    expressiveness: Number($("opt-expressiveness").value || 1),
    head_motion: $("opt-head").checked,
  };
  if ($("opt-method").value) out.method = $("opt-method").value;
  if ($("opt-renders").value) out.budget = { renders: Number($("opt-renders").value) };
  return out;
}

$("options").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  showError(null);
  if (!rig) return showError("upload or choose a rig first");
  if (!frames.length) return showError("drop the frames first");
  const body = new FormData();
  body.append("rig_id", rig.id);
  for (const f of frames) body.append("frames", f, f.name);
  body.append("options", JSON.stringify(options()));
  if ($("opt-fps").value) body.append("fps", $("opt-fps").value);
  $("job-start").disabled = true;
  try {
    const job = await json("/jobs", { method: "POST", body });
    jobView.open(job, rig);
    await listJobs();
  } catch (err) {
    showError(err);
  } finally {
    $("job-start").disabled = false;
  }
});

// -- past jobs ---------------------------------------------------------------------------------------------
async function listJobs() {
  if (!getKey()) return;
  try {
    const page = await json("/jobs?limit=50");
    $("jobs").replaceChildren(...page.items.map((j) => {
      const tr = document.createElement("tr");
      tr.dataset.job = j.id;
      const created = new Date(j.created_at * 1000).toLocaleString();
      for (const text of [j.id, j.state, framesText(j), created]) {
        tr.append(Object.assign(document.createElement("td"), { textContent: text }));
      }
      const open = Object.assign(document.createElement("button"), { type: "button", textContent: "Open" });
      open.addEventListener("click", () => openJob(j));
      const td = document.createElement("td");
      td.append(open);
      tr.append(td);
      return tr;
    }));
  } catch (err) { showError(err); }
}

async function openJob(j) {
  showError(null);
  let jobRig = rig && rig.id === j.rig_id ? rig : null;
  if (!jobRig) {
    try { jobRig = await json(`/rigs/${j.rig_id}`); } catch { jobRig = null; /* rig deleted: no head framing */ }
  }
  jobView.open(j, jobRig);
}

$("jobs-refresh").addEventListener("click", () => listJobs());

if (getKey()) { $("key-state").textContent = "key from this tab's session"; useKey(); }
