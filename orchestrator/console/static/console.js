// The operator console: plain JavaScript, no framework, no build step, nothing from elsewhere.
// It only talks to the orchestrator that served it; the control loop never waits for this page
// (the server copies ticks to the event stream; a slow page just shows the newest frame later).
"use strict";

const $ = (id) => document.getElementById(id);
const AXIS = { forward: 0, backward: 0, left: 1, right: 1, upward: 2, downward: 2 };
const KEYS = { w: "forward", s: "backward", a: "left", d: "right", q: "upward", e: "downward" };
const ui = {
  options: null, episode: null, summary: null, source: null, ticks: [], console: null, key: null,
  pad: { dirs: [], gripper: "open", slight: false }, frameWanted: null, frameBusy: false, timeline: null,
};

// -- talking to the orchestrator ---------------------------------------------------------------
class Unauthorized extends Error {}

async function api(method, path, body) {
  const init = { method, credentials: "same-origin", headers: {} };
  if (body !== undefined) {
    init.headers["content-type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const res = await fetch(path, init);
  if (res.status === 401 && path !== "/v1/auth/session") {
    signIn();
    throw new Unauthorized("sign in first");
  }
  const data = (res.headers.get("content-type") || "").includes("json") ? await res.json() : null;
  if (!res.ok) throw new Error((data && data.detail) || `${res.status} ${res.statusText}`);
  return data;
}

function say(message, error = false) {
  const status = $("status");
  status.textContent = message;
  status.className = error ? "error" : "";
}

function failed(err) {
  if (!(err instanceof Unauthorized)) say(err.message, true);
}

function signIn() {
  const dialog = $("signin");
  if (!dialog.open) dialog.showModal();
  $("signin-token").focus();
}

$("signin-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  try {
    await api("POST", "/v1/auth/session", { token: $("signin-token").value });
    $("signin-token").value = "";
    $("signin-error").textContent = "";
    $("signin").close();
    say("signed in");
    await init();
  } catch (err) {
    $("signin-error").textContent = err.message;
  }
});

// -- start and attach --------------------------------------------------------------------------
function option(value, text) {
  const o = document.createElement("option");
  o.value = value;
  o.textContent = text;
  return o;
}

async function init() {
  ui.options = await api("GET", "/v1/console/options");
  const task = $("start-task");
  task.replaceChildren(...ui.options.tasks.map((t) => option(t.name, t.name)));
  $("start-method").replaceChildren(...ui.options.methods.map((m) => option(m, m)));
  $("failure-type").replaceChildren(...ui.options.failure_types.map((f) => option(f.name, f.name.replaceAll("_", " "))));
  fillVariants();
  $("operator-name").value = localStorage.getItem("phoenix-operator") || "";
  await refreshRunning();
  const wanted = location.hash.match(/episode=(\d+)/);
  if (wanted) await attach(Number(wanted[1]));
}

function fillVariants() {
  const task = ui.options.tasks.find((t) => t.name === $("start-task").value);
  $("start-variant").replaceChildren(option("", "none"), ...(task ? task.variants : []).map((v) => option(v, v)));
}

$("start-task").addEventListener("change", fillVariants);

$("start-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const body = { task: $("start-task").value, method: $("start-method").value, seed: Number($("start-seed").value) };
  if ($("start-variant").value) body.variant = $("start-variant").value;
  if ($("start-max-steps").value) body.max_steps = Number($("start-max-steps").value);
  if (body.method === "human") {
    body.human_every = Number($("start-every").value || 0);
    body.human_timeout_s = Number($("start-timeout").value || 10);
  }
  try {
    const started = await api("POST", "/v1/episodes", body);
    say(`started episode ${started.episode_id}`);
    await attach(started.episode_id);
  } catch (err) {
    failed(err);
  }
});

async function refreshRunning() {
  const { episodes } = await api("GET", "/v1/episodes");
  const running = episodes.filter((e) => e.state === "running");
  $("attach-select").replaceChildren(...running.map((e) => option(e.episode_id, `${e.episode_id}: ${e.task} ${e.method} seed ${e.seed}`)));
  $("attach-button").disabled = running.length === 0;
}

$("attach-refresh").addEventListener("click", () => refreshRunning().catch(failed));
$("attach-button").addEventListener("click", () => {
  if ($("attach-select").value) attach(Number($("attach-select").value)).catch(failed);
});

async function attach(id) {
  if (ui.source) ui.source.close();
  ui.episode = id;
  ui.ticks = [];
  ui.ended = null;
  ui.console = null;
  ui.key = sessionStorage.getItem(`phoenix-key-${id}`);
  history.replaceState(null, "", `#episode=${id}`);
  $("ticks").tBodies[0].replaceChildren();
  $("outcome").textContent = "";
  ui.summary = await api("GET", `/v1/episodes/${id}`);
  const s = ui.summary;
  $("episode-title").textContent = `Episode ${id}: ${s.task}${s.variant ? " (" + s.variant + ")" : ""}, ${s.method}, seed ${s.seed}`;
  const task = ui.options.tasks.find((t) => t.name === s.task);
  $("progress").max = s.max_steps || (task ? task.horizon : 1);
  loadTaxonomy(s.task, s.variant).catch(failed);
  listen(id);
}

// The stream sends every tick so far, then each new one, and `state` on every console change.
// A dropped connection reconnects by itself with Last-Event-ID, so only missed ticks come. If
// the browser gives up on it (it closes the stream), or a tick ever arrives out of order, the
// page opens a new stream: that one starts from tick 0 and the ticks already shown are skipped,
// so the page ends up with every tick once.
function listen(id) {
  if (ui.source) ui.source.close();
  clearTimeout(ui.reopen);
  const source = new EventSource(`/v1/episodes/${id}/events?state=true`);
  ui.source = source;
  ui.streams = (ui.streams || 0) + 1;
  source.addEventListener("tick", (ev) => {
    const t = JSON.parse(ev.data);
    if (t.tick > ui.ticks.length) return reopen(id, 0); // a gap: start over rather than skip ticks
    onTick(t);
  });
  source.addEventListener("state", (ev) => onState(JSON.parse(ev.data)));
  source.addEventListener("end", (ev) => {
    ui.ended = id;
    onEnd(JSON.parse(ev.data));
    source.close();
  });
  source.addEventListener("open", () => say(`watching episode ${id}`));
  source.addEventListener("error", () => {
    ui.drops = (ui.drops || 0) + 1;
    if (source.readyState === EventSource.CLOSED) {
      say("the event stream closed: reconnecting…", true);
      reopen(id, 1000);
    } else {
      say("connection lost: reconnecting…", true);
    }
  });
}

function reopen(id, delay_ms) {
  if (ui.source) ui.source.close();
  clearTimeout(ui.reopen);
  ui.reopen = setTimeout(async () => {
    if (ui.episode !== id || ui.ended === id) return;
    try {
      await api("GET", `/v1/episodes/${id}`); // still there, and still signed in
    } catch (err) {
      if (err instanceof TypeError) return reopen(id, 2000); // the network is still away: try again
      return failed(err); // gone, or signed out: the page says so
    }
    listen(id);
  }, delay_ms);
}

// -- what the episode does ---------------------------------------------------------------------
function describe(instruction) {
  return instruction ? `[${instruction.index}] ${instruction.text}` : "-";
}

function verdictText(v) {
  if (!v) return "no MCM in this episode";
  if (v.error) return `no answer: ${v.error}`;
  if (!v.failure) return "no failure";
  return `failure (${v.failure_type || "?"}): ${v.reflection || ""} Goal: ${v.goal || "-"}. Corrected: ${describe(v.instruction)}`;
}

function tickVerdict(t) {
  if (t.advice) return t.advice;
  if (t.decided_by === "mcm" || "corrector" in t.latency_ms) {
    return { failure: t.failure, failure_type: t.failure_type, reflection: t.reflection, goal: t.goal,
             instruction: t.decided, error: t.corrector_error };
  }
  return null;
}

function showFrame(url) {
  // Only the newest frame is fetched: a slow page skips frames instead of falling behind.
  ui.frameWanted = url;
  if (ui.frameBusy) return;
  const img = $("frame");
  const next = ui.frameWanted;
  ui.frameBusy = true;
  img.onload = img.onerror = () => {
    ui.frameBusy = false;
    if (ui.frameWanted !== next) showFrame(ui.frameWanted);
  };
  img.src = next;
}

function onTick(t) {
  if (t.tick < ui.ticks.length) return; // already shown (a reconnect that resent it)
  ui.ticks.push(t);
  $("progress").value = t.step + 4;
  if (!ui.console || !ui.console.waiting) { // a waiting tick's frame and verdict stay up until it is decided
    $("tick-number").textContent = t.tick;
    $("step-number").textContent = t.step;
    showFrame(t.frame_url);
    $("proposal").textContent = describe(t.proposal);
    $("mcm").textContent = verdictText(tickVerdict(t));
  }
  const by = t.decided_by === "human" ? `human (${t.operator}, ${t.human_action})` : t.decided_by;
  $("decided").textContent = `${describe(t.decided)} (by ${by})`;
  $("latency").textContent = Object.entries(t.latency_ms).map(([k, v]) => `${k} ${v.toFixed(0)} ms`).join(", ");
  const row = document.createElement("tr");
  if (t.decided_by === "human") row.className = "human";
  else if (t.decided.index !== t.proposal.index) row.className = "corrected";
  for (const text of [t.tick, describe(t.proposal), describe(t.decided), by]) {
    const cell = document.createElement("td");
    cell.textContent = text;
    row.append(cell);
  }
  const body = $("ticks").tBodies[0];
  body.prepend(row);
  while (body.rows.length > 300) body.deleteRow(-1);
  if (!ui.pad.dirs.length && !ui.pad.slight && t.decided.index > 0) {
    ui.pad.gripper = ui.options.vocabulary[t.decided.index].gripper; // follow the arm until the person picks
    renderPad();
  }
}

function onEnd(end) {
  const outcome = $("outcome");
  outcome.textContent = `${end.state}: ${end.reason} after ${end.steps} steps`;
  outcome.className = `outcome ${end.success ? "success" : "failure"}`;
  $("waiting").hidden = true;
  say(`episode ${ui.episode} ${end.state}`);
  refreshRunning().catch(failed);
}

function holding() {
  return Boolean(ui.key && ui.console && ui.console.operator === $("operator-name").value.trim());
}

function onState(s) {
  // States come both on the stream and in the answers to this page's actions, so an older one
  // can arrive after a newer one (an action's answer after the stream's next change): keep the
  // newest. A stale "waiting" state would freeze the tick display for the rest of the episode.
  if (ui.console && s.version < ui.console.version) return;
  ui.console = s;
  $("holder").textContent = s.operator ? `${s.operator} holds the controls.` : "Nobody holds the controls.";
  const name = $("operator-name").value.trim();
  $("take").textContent = s.operator && s.operator !== name ? `Take over from ${s.operator}` : "Take the controls";
  if (ui.key && s.operator !== name) { // someone took over: this key is dead
    ui.key = null;
    sessionStorage.removeItem(`phoenix-key-${ui.episode}`);
  }
  const pause = $("pause");
  pause.firstChild.textContent = s.paused ? "Resume " : "Pause ";
  pause.setAttribute("aria-pressed", String(s.paused));
  const mine = holding();
  for (const b of document.querySelectorAll(".needs-controls")) b.disabled = !mine;
  $("accept").disabled = $("reject").disabled = !mine || !s.waiting;
  $("release").disabled = !mine;
  const w = s.waiting;
  const banner = $("waiting");
  banner.hidden = !w;
  banner.dataset.tick = w ? w.tick : "";
  if (w) {
    showFrame(w.frame_url);
    $("tick-number").textContent = w.tick;
    $("step-number").textContent = w.step;
    $("proposal").textContent = describe(w.proposal);
    $("mcm").textContent = verdictText(w.advice);
    if (w.advice && w.advice.goal && !$("goal").value) $("goal").value = w.advice.goal;
    renderWaiting();
  }
}

function renderWaiting() {
  const w = ui.console && ui.console.waiting;
  if (!w) return;
  const why = { paused: "the episode is paused", flagged: "the MCM flagged it", every: "it is a checkpoint tick" }[w.why];
  const left = w.deadline === null ? "" : ` ${Math.max(0, w.deadline - Date.now() / 1000).toFixed(0)} s before the proposal stands.`;
  $("waiting").textContent = `Tick ${w.tick} waits for a decision: ${why}. Without one it runs ${describe(w.default)}${left}`;
}

setInterval(renderWaiting, 500);

// -- the controls ------------------------------------------------------------------------------
$("operator-name").addEventListener("change", () => {
  localStorage.setItem("phoenix-operator", $("operator-name").value.trim());
  if (ui.console) onState(ui.console);
});

$("take").addEventListener("click", async () => {
  const operator = $("operator-name").value.trim();
  if (!operator) {
    say("give your name to take the controls", true);
    $("operator-name").focus();
    return;
  }
  if (ui.episode === null) return say("start or attach to an episode first", true);
  localStorage.setItem("phoenix-operator", operator);
  const force = Boolean(ui.console && ui.console.operator && ui.console.operator !== operator);
  try {
    const taken = await api("POST", `/v1/episodes/${ui.episode}/controls`, { operator, force });
    ui.key = taken.key;
    sessionStorage.setItem(`phoenix-key-${ui.episode}`, taken.key);
    onState(taken.state);
    say(`${operator} holds the controls`);
  } catch (err) {
    failed(err);
  }
});

$("release").addEventListener("click", async () => {
  try {
    const answer = await api("DELETE", `/v1/episodes/${ui.episode}/controls`, { key: ui.key });
    ui.key = null;
    sessionStorage.removeItem(`phoenix-key-${ui.episode}`);
    onState(answer.state);
  } catch (err) {
    failed(err);
  }
});

async function act(name) {
  if (!holding()) return say("take the controls first", true);
  try {
    onState(await api("POST", `/v1/episodes/${ui.episode}/${name}`, { key: ui.key }));
    say(`${name}: done`);
  } catch (err) {
    failed(err);
  }
}

const togglePause = () => act(ui.console && ui.console.paused ? "resume" : "pause");
$("pause").addEventListener("click", togglePause);
$("step").addEventListener("click", () => act("step"));
$("accept").addEventListener("click", () => act("accept"));
$("reject").addEventListener("click", () => act("reject"));
$("stop").addEventListener("click", async () => {
  try {
    await api("POST", `/v1/episodes/${ui.episode}/stop`);
    say(`episode ${ui.episode} stops after its current tick`);
  } catch (err) {
    failed(err);
  }
});

// -- the direction pad: every vocabulary entry --------------------------------------------------
function padInstruction() {
  if (ui.pad.slight) return ui.options.vocabulary[0];
  if (!ui.pad.dirs.length) return null;
  const want = [...ui.pad.dirs].sort().join(" ");
  return ui.options.vocabulary.find((v) => v.gripper === ui.pad.gripper && [...v.directions].sort().join(" ") === want);
}

function renderPad() {
  for (const b of document.querySelectorAll("#pad .dir")) b.setAttribute("aria-pressed", String(ui.pad.dirs.includes(b.dataset.dir)));
  $("slight").setAttribute("aria-pressed", String(ui.pad.slight));
  $("gripper").firstChild.textContent = `gripper ${ui.pad.gripper} `;
  $("gripper").setAttribute("aria-pressed", String(ui.pad.gripper === "closed"));
  $("instruction").textContent = ui.options ? describe(padInstruction()) : "-";
}

function toggleDirection(dir) {
  const dirs = ui.pad.dirs;
  ui.pad.slight = false;
  if (dirs.includes(dir)) {
    dirs.splice(dirs.indexOf(dir), 1);
  } else {
    ui.pad.dirs = dirs.filter((d) => AXIS[d] !== AXIS[dir]); // the opposite word replaces its axis
    ui.pad.dirs.push(dir);
    if (ui.pad.dirs.length > 2) ui.pad.dirs.shift(); // at most two directions: the oldest goes
  }
  renderPad();
}

function toggleGripper() {
  ui.pad.gripper = ui.pad.gripper === "open" ? "closed" : "open";
  renderPad();
}

function toggleSlight() {
  ui.pad.slight = !ui.pad.slight;
  if (ui.pad.slight) ui.pad.dirs = [];
  renderPad();
}

function clearPad() {
  ui.pad.dirs = [];
  ui.pad.slight = false;
  renderPad();
}

for (const b of document.querySelectorAll("#pad .dir")) b.addEventListener("click", () => toggleDirection(b.dataset.dir));
$("gripper").addEventListener("click", toggleGripper);
$("slight").addEventListener("click", toggleSlight);
$("pad-clear").addEventListener("click", clearPad);

async function loadTaxonomy(task, variant) {
  const query = new URLSearchParams({ task });
  if (variant) query.set("variant", variant);
  const taxonomy = await api("GET", `/v1/console/taxonomy?${query}`);
  $("subgoals").replaceChildren(...taxonomy.subgoals.map((g) => option(g, g)));
  if (!$("goal").value && taxonomy.subgoals.length) $("goal").value = taxonomy.subgoals[0];
  await fillReflection();
}

async function fillReflection() {
  const goal = $("goal").value.trim();
  if (!goal) return;
  const query = new URLSearchParams({ failure_type: $("failure-type").value, goal });
  $("reflection").value = (await api("GET", `/v1/console/reflection?${query}`)).reflection;
}

$("failure-type").addEventListener("change", () => fillReflection().catch(failed));
$("goal").addEventListener("change", () => fillReflection().catch(failed));

async function sendOverride() {
  if (!holding()) return say("take the controls first", true);
  const instruction = padInstruction();
  if (!instruction) return say("pick a direction (or the slight adjustment) on the pad first", true);
  const goal = $("goal").value.trim();
  if (!goal) {
    $("goal").focus();
    return say("give the correction goal", true);
  }
  const body = { key: ui.key, instruction: instruction.index, failure_type: $("failure-type").value, goal,
                 reflection: $("reflection").value.trim() || null };
  const waiting = ui.console && ui.console.waiting;
  try {
    onState(await api("POST", `/v1/episodes/${ui.episode}/override`, body));
    say(waiting ? `tick ${waiting.tick} runs ${describe(instruction)}` : `the next tick runs ${describe(instruction)}`);
    clearPad();
  } catch (err) {
    failed(err);
  }
}

$("override-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  sendOverride();
});

// Shortcuts work anywhere but in a text field (Escape there leaves it); Enter and Space on a
// focused button stay that button's.
document.addEventListener("keydown", (ev) => {
  if (ev.ctrlKey || ev.metaKey || ev.altKey || $("signin").open || !$("review").hidden) return;
  const target = ev.target;
  const key = ev.key === " " ? "space" : ev.key.toLowerCase();
  if (target.matches("input, textarea, select")) {
    if (key === "escape") target.blur();
    return;
  }
  if (target.matches("button, summary") && (key === "enter" || key === "space")) return;
  if (KEYS[key]) toggleDirection(KEYS[key]);
  else if (key === "g") toggleGripper();
  else if (key === "x") toggleSlight();
  else if (key === "escape") clearPad();
  else if (key === "enter") sendOverride();
  else if (key === "space") togglePause();
  else if (key === "n") act("step");
  else if (key === "y") act("accept");
  else if (key === "r") act("reject");
  else return;
  ev.preventDefault();
});

// -- review: the log -------------------------------------------------------------------------
function showView(live) {
  $("live").hidden = !live;
  $("review").hidden = live;
  $("tab-live").setAttribute("aria-pressed", String(live));
  $("tab-review").setAttribute("aria-pressed", String(!live));
  if (!live) refreshReview().catch(failed);
}

$("tab-live").addEventListener("click", () => showView(true));
$("tab-review").addEventListener("click", () => showView(false));
$("review-refresh").addEventListener("click", () => refreshReview().catch(failed));

async function refreshReview() {
  const { episodes } = await api("GET", "/v1/log/episodes");
  const rows = episodes.map((e) => {
    const row = document.createElement("tr");
    const outcome = e.success === null ? (e.reason || "running") : `${e.success ? "success" : "failure"} (${e.reason})`;
    for (const text of [e.episode_id, e.task, e.method, e.seed, outcome, e.ticks, e.corrections, e.human_decisions,
                        e.operators.join(", ")]) {
      const cell = document.createElement("td");
      cell.textContent = text;
      row.append(cell);
    }
    const open = document.createElement("button");
    open.type = "button";
    open.textContent = "Timeline";
    open.setAttribute("aria-label", `timeline of episode ${e.episode_id}`);
    open.addEventListener("click", () => openTimeline(e.episode_id).catch(failed));
    const cell = document.createElement("td");
    cell.append(open);
    row.append(cell);
    return row;
  });
  $("episodes").tBodies[0].replaceChildren(...rows);
  await refreshResults();
}

// The evaluation tables and lifelong curves: pictures with their markdown table beside them.
async function refreshResults() {
  const { results } = await api("GET", "/v1/results");
  $("results-empty").hidden = results.length > 0;
  $("results").replaceChildren(...results.map((r) => {
    const item = document.createElement("figure");
    item.className = `result ${r.kind}`;
    item.dataset.path = r.path;
    const img = document.createElement("img");
    img.src = `${r.url}?t=${r.modified}`; // a rewritten picture is fetched again
    const what = { table: "evaluation table", lifelong: "lifelong curve", other: "picture" }[r.kind];
    img.alt = `${what} ${r.path}`;
    const caption = document.createElement("figcaption");
    caption.textContent = `${what}: ${r.path} (folder ${r.root}), ${new Date(r.modified * 1000).toLocaleString()}`;
    const side = document.createElement("div");
    side.append(caption);
    if (r.markdown) {
      const pre = document.createElement("pre");
      pre.textContent = r.markdown;
      pre.setAttribute("aria-label", `the table of ${r.path}`);
      side.append(pre);
    }
    item.append(img, side);
    return item;
  }));
}

async function openTimeline(id) {
  ui.timeline = await api("GET", `/v1/log/episodes/${id}`);
  const { episode, ticks } = ui.timeline;
  $("timeline").hidden = false;
  $("timeline-title").textContent = `Timeline of episode ${id}: ${episode.task}, ${episode.method}, ${episode.reason || "running"}`;
  $("strip").replaceChildren(...ticks.map((t, i) => {
    const b = document.createElement("button");
    b.type = "button";
    b.className = t.decided_by === "human" ? "human" : (t.decided.index !== t.proposal.index ? "corrected" : "");
    b.setAttribute("aria-label", `tick ${t.tick}, decided by ${t.decided_by}`);
    b.addEventListener("click", () => showTimelineTick(i));
    return b;
  }));
  $("scrub").max = Math.max(0, ticks.length - 1);
  showTimelineTick(0);
  $("scrub").focus();
}

function showTimelineTick(i) {
  const t = ui.timeline && ui.timeline.ticks[i];
  if (!t) return;
  $("scrub").value = i;
  $("scrub").setAttribute("aria-valuetext", `tick ${t.tick}`);
  [...$("strip").children].forEach((b, j) => b.classList.toggle("current", j === i));
  if (t.frame_url) $("timeline-frame").src = t.frame_url;
  const by = t.human ? `human (${t.human.operator}, ${t.human.action})` : t.decided_by;
  const rows = [["tick", `${t.tick} (step ${t.step})`], ["proposal", describe(t.proposal)], ["decided", `${describe(t.decided)} (by ${by})`],
                ["verdict", t.failure ? `${t.failure_type}: ${t.reflection} Goal: ${t.goal}` : (t.corrector_error || "no failure")],
                ["MCM advice", t.human && t.human.advice ? verdictText(t.human.advice) : "-"],
                ["latency", Object.entries(t.latency_ms).map(([k, v]) => `${k} ${v.toFixed(0)} ms`).join(", ")]];
  $("timeline-detail").replaceChildren(...rows.flatMap(([k, v]) => {
    const dt = document.createElement("dt");
    dt.textContent = k;
    const dd = document.createElement("dd");
    dd.textContent = v;
    return [dt, dd];
  }));
}

$("scrub").addEventListener("input", () => showTimelineTick(Number($("scrub").value)));

window.addEventListener("hashchange", () => {
  const wanted = location.hash.match(/episode=(\d+)/);
  if (wanted && Number(wanted[1]) !== ui.episode) attach(Number(wanted[1])).catch(failed);
});

renderPad();
init().catch(failed);
