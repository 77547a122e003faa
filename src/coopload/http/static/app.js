// The compare page: analytic allocation against the QP, live through POST /v1/compare.
// Plain JavaScript, no framework, no external URL: only this service's own endpoints.
"use strict";

const METHODS = ["analytic", "qp"];
const AXES = ["x", "y", "z"];
const TOKEN_KEY = "coopload.token";
const BAR_SPAN = 1.5; // a bar's track is 0 to 150 % of its limit; the mark is at 100 %

const $ = (id) => document.getElementById(id);

const state = {
  auth: false,
  token: sessionStorage.getItem(TOKEN_KEY) || "",
  capacity: false, // POST /v1/capacity listed in /openapi.json
  robots: {}, // name -> catalog entry (GET /v1/robots): joint torque ratings
  examples: [],
  base: null, // the request as loaded or pasted
  startArm: 0, // the arm the disturbance sat on in `base`
  structure: "", // arms, joints and limits the columns were built for
  rows: { analytic: null, qp: null },
  inflight: false,
  dirty: false,
  inputs: [], // timestamps of input events not yet sent
  updates: 0,
  capacityBusy: false,
  placements: false, // POST /v1/placements listed in /openapi.json
  placing: false,
};

// Read by the browser tests and benchmarks/page_latency.py.
window.coopload = { samples: [], lastRequest: null, lastResponse: null, lastPlacement: null };

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k.startsWith("data-")) node.setAttribute(k, v);
    else node[k] = v;
  }
  for (const c of children) node.append(c);
  return node;
}

function fmt(x, digits = 3) {
  if (x === null || x === undefined) return "–";
  const a = Math.abs(x);
  if (a < 5e-7) return (0).toFixed(digits); // rounding noise of the solve, not a value
  if (a < 1e-3 || a >= 1e5) return x.toExponential(2);
  return x.toFixed(digits);
}

function norm(v) {
  return Math.hypot(...v);
}

function showError(message) {
  const box = $("error");
  box.textContent = message || "";
  box.hidden = !message;
}

function describe(body, status) {
  if (body && Array.isArray(body.detail)) return body.detail.map((d) => `${d.field}: ${d.message}`).join("; ");
  return `HTTP ${status}`;
}

async function api(path, body) {
  const headers = {};
  if (state.token) headers.Authorization = "Bearer " + state.token;
  const options = { headers };
  if (body !== undefined) {
    options.method = "POST";
    headers["Content-Type"] = "application/json";
    options.body = body;
  }
  const response = await fetch(path, options);
  const data = await response.json().catch(() => null);
  if (!response.ok) {
    const error = new Error(describe(data, response.status));
    error.status = response.status;
    throw error;
  }
  return data;
}

// --- limits, resolved as the service does: the request's, else the robot's ratings ----------

function armName(arm, i) {
  return arm.name || `arm${i + 1}`;
}

function torqueLimits(arm, n) {
  if (Array.isArray(arm.torque_limit)) return arm.torque_limit;
  if (arm.robot && state.robots[arm.robot]) return state.robots[arm.robot].joints.map((j) => j.torque_limit);
  return new Array(n).fill(null);
}

function triple(v) {
  if (v === null || v === undefined) return [null, null, null];
  return Array.isArray(v) ? v : [v, v, v];
}

function internalLimits(arm, request) {
  const limit = arm.internal_limit || request.internal_limit || {};
  return { force: triple(limit.force), torque: triple(limit.torque) };
}

// --- the disturbance controls --------------------------------------------------------------

function direction() {
  const az = (Number($("azimuth").value) * Math.PI) / 180;
  const el = (Number($("elevation").value) * Math.PI) / 180;
  const clean = (c) => (Math.abs(c) < 1e-12 ? 0 : c);
  return [clean(Math.cos(el) * Math.cos(az)), clean(Math.cos(el) * Math.sin(az)), clean(Math.sin(el))];
}

function sliderForce() {
  const magnitude = Number($("magnitude").value);
  return direction().map((c) => c * magnitude);
}

function currentRequest() {
  const request = structuredClone(state.base);
  const d = Number($("arm").value);
  const force = sliderForce();
  request.arms.forEach((arm, i) => {
    if (i === state.startArm && i !== d && arm.disturbance) arm.disturbance = { ...arm.disturbance, force: [0, 0, 0] };
  });
  const arm = request.arms[d];
  arm.disturbance = { torque: [0, 0, 0], ...(arm.disturbance || {}), force };
  return request;
}

function showControls() {
  $("magnitude-out").textContent = `${Number($("magnitude").value).toFixed(1)} N`;
  $("azimuth-out").textContent = `${$("azimuth").value}°`;
  $("elevation-out").textContent = `${$("elevation").value}°`;
  $("force-out").textContent = "(" + sliderForce().map((c) => fmt(c, 2)).join(", ") + ")";
}

function setBase(request) {
  if (!request || !Array.isArray(request.arms) || request.arms.length === 0) {
    throw new Error("a request needs 'arms', a list of at least one arm");
  }
  state.base = request;
  const f = (arm) => (arm.disturbance && arm.disturbance.force) || [0, 0, 0];
  let d = request.arms.findIndex((arm) => norm(f(arm)) > 0);
  if (d < 0) d = 0;
  state.startArm = d;
  const arms = $("arm");
  arms.textContent = "";
  request.arms.forEach((arm, i) => arms.append(el("option", { value: String(i), textContent: armName(arm, i) })));
  arms.value = String(d);
  const force = f(request.arms[d]);
  const magnitude = norm(force);
  const slider = $("magnitude");
  slider.max = String(Math.max(100, Math.ceil((2 * magnitude) / 10) * 10));
  slider.value = String(magnitude);
  if (magnitude > 0) {
    $("elevation").value = String(Math.round((Math.asin(force[2] / magnitude) * 180) / Math.PI));
    $("azimuth").value = String(Math.round((Math.atan2(force[1], force[0]) * 180) / Math.PI));
  }
  $("request-text").value = JSON.stringify(request, null, 2);
  showControls();
  changed(performance.now());
}

// --- requests: one at a time; inputs during a request are sent together after it ------------

function changed(t) {
  state.inputs.push(t);
  state.dirty = true;
  document.body.dataset.busy = "1";
  send();
}

function send() {
  if (state.inflight || !state.dirty) {
    if (!state.inflight) document.body.dataset.busy = "0";
    return;
  }
  state.dirty = false;
  const inputs = state.inputs;
  state.inputs = [];
  const request = currentRequest();
  const body = JSON.stringify(request);
  state.inflight = true;
  const t0 = performance.now();
  api("/v1/compare", body)
    .then((answer) => {
      const rtt = performance.now() - t0;
      window.coopload.lastRequest = request;
      window.coopload.lastResponse = answer;
      render(request, answer);
      showError("");
      // after the frame that shows it has been painted
      requestAnimationFrame(() => setTimeout(() => {
        const now = performance.now();
        const latencies = inputs.map((t) => now - t);
        const samples = window.coopload.samples;
        for (const latency of latencies) samples.push({ latency_ms: latency, rtt_ms: rtt });
        if (samples.length > 10000) samples.splice(0, samples.length - 10000);
        $("timing").textContent = `update ${Math.max(...latencies).toFixed(0)} ms · round trip ${rtt.toFixed(1)} ms`;
        finish();
      }, 0));
      if (state.capacity) capacity(body);
    })
    .catch((error) => {
      $("results").classList.add("stale");
      showError(error.status === 401 ? "the token was refused: enter the service's token" : error.message);
      if (error.status === 401) askToken();
      finish();
    });
}

function finish() {
  state.inflight = false;
  state.updates += 1;
  document.body.dataset.updates = String(state.updates);
  send();
}

// --- the two columns -----------------------------------------------------------------------

function barRow(name, label, limit, unit) {
  const fill = el("span", { class: "fill" });
  const value = el("span", { class: "val" });
  const track = el("span", { class: limit ? "track" : "track nolimit" }, fill);
  if (limit) track.append(el("span", { class: "mark" }));
  const row = el("div", { class: "bar-row", "data-limit": name, title: name }, el("span", { class: "lbl" }, label),
    track, value);
  return { row, fill, value, limit, unit, name };
}

function structureOf(request, answer) {
  return JSON.stringify(answer.analytic.arms.map((arm, i) => [arm.name,
    arm.torque ? torqueLimits(request.arms[i], arm.torque.length) : null, internalLimits(request.arms[i], request)]));
}

function build(request, answer) {
  for (const method of METHODS) {
    const col = $("col-" + method);
    col.textContent = "";
    const rows = [];
    col.append(el("h2", {}, method === "qp" ? "QP (largest α within the limits)" : "Analytic (paper, eqs. 12–16)"));
    col.append(el("div", { class: "summary" },
      el("div", { class: "alpha" }, "α = ", el("span", { id: "alpha-" + method, class: "alpha-value" })),
      el("div", {}, el("span", { id: "status-" + method, class: "status" }), " · max |value|/limit ",
        el("span", { id: "ratio-" + method })),
      el("div", { class: "residual" }, "residual on the object: ", el("span", { id: "residual-" + method })),
      el("div", { id: "violations-" + method, class: "violations" })));
    answer[method].arms.forEach((arm, i) => {
      const spec = request.arms[i];
      const box = el("div", { class: "arm" }, el("h3", {}, arm.name, i === Number($("arm").value) ? " (disturbed)" : ""));
      if (arm.torque) {
        const limits = torqueLimits(spec, arm.torque.length);
        const group = el("div", { class: "group" }, el("h4", {}, "joint torque τ [N·m] against its limit"));
        arm.torque.forEach((_, j) => {
          const r = barRow(`${arm.name}.torque[${j}]`, `τ[${j}]`, limits[j], "N·m");
          r.get = (a) => a.arms[i].torque[j];
          rows.push(r);
          group.append(r.row);
        });
        box.append(group);
      } else {
        box.append(el("p", { class: "note" }, "grasp-only arm: no joint torques"));
      }
      const limits = internalLimits(spec, request);
      const group = el("div", { class: "group" }, el("h4", {}, "internal wrench (object axes) [N, N·m]"));
      for (const part of ["force", "torque"]) {
        AXES.forEach((axis, k) => {
          const r = barRow(`${arm.name}.internal.${part}[${k}]`, `${part === "force" ? "f" : "m"}${axis}`,
            limits[part][k], part === "force" ? "N" : "N·m");
          r.get = (a) => a.arms[i].internal_wrench[part][k];
          rows.push(r);
          group.append(r.row);
        });
      }
      box.append(group);
      col.append(box);
    });
    state.rows[method] = rows;
  }
}

// what a controller may do with each status (the README's table "What to command, per status")
const STATUS_MEANING = {
  optimal: "within every limit: command these wrenches",
  limit_violated: "the analytic answer breaks the limits listed below: do not command it as it is",
  infeasible: "no alpha meets the limits: least-violation wrenches",
  solver_failed: "the backend failed: nominal share, no compensation",
  timeout: "past the time limit: nominal share, no compensation",
};

function alphaText(alpha) {
  if (alpha === null || alpha === undefined) return "– (infeasible)";
  if (Array.isArray(alpha)) return "[" + alpha.map((a) => a.toFixed(3)).join(", ") + "]";
  return alpha.toFixed(4);
}

function update(method, answer) {
  const a = answer[method];
  const alpha = $("alpha-" + method);
  alpha.textContent = alphaText(a.alpha);
  alpha.dataset.alpha = JSON.stringify(a.alpha);
  const status = $("status-" + method);
  status.textContent = a.status;
  status.className = "status " + a.status;
  status.title = STATUS_MEANING[a.status] || "";
  $("ratio-" + method).textContent = fmt(a.max_limit_ratio);
  const f = a.residual.force;
  const t = a.residual.torque;
  $("residual-" + method).textContent =
    `|f| ${fmt(norm(f), 2)} N (${f.map((c) => fmt(c, 2)).join(", ")}), |m| ${fmt(norm(t), 2)} N·m`;
  const broken = new Map(a.violations.map((v) => [v.name, v]));
  const active = new Set(a.active_limits);
  for (const r of state.rows[method]) {
    const value = r.get(a);
    const over = broken.has(r.name);
    if (r.limit) {
      const ratio = Math.abs(value) / r.limit;
      r.fill.style.width = `${(Math.min(ratio, BAR_SPAN) / BAR_SPAN) * 100}%`;
      r.value.textContent = `${fmt(value, 2)} / ${fmt(r.limit, 1)}`;
      r.row.classList.toggle("clipped", ratio > BAR_SPAN);
    } else {
      r.value.textContent = `${fmt(value, 2)} ${r.unit}`;
    }
    r.row.classList.toggle("over", over);
    r.row.classList.toggle("active", !over && active.has(r.name));
  }
  const box = $("violations-" + method);
  const list = a.status === "infeasible" ? a.conflicts : a.violations;
  box.className = list.length ? "violations broken" : "violations ok";
  const head = a.status === "infeasible" ? "infeasible; limits that must give way"
    : `${list.length} limit${list.length > 1 ? "s" : ""} broken`;
  box.textContent = list.length
    ? `${head}: ` + list.map((v) => `${v.name} +${fmt(v.excess, 2)}`).join(", ")
    : "every limit kept";
  if (a.warnings.length) box.textContent += " · " + a.warnings.join(" · ");
}

function render(request, answer) {
  const structure = structureOf(request, answer) + $("arm").value;
  if (structure !== state.structure) {
    build(request, answer);
    state.structure = structure;
  }
  for (const method of METHODS) update(method, answer);
  $("results").classList.remove("stale");
}

// --- the capacity panel: only when the service lists POST /v1/capacity in /openapi.json ----
// (the capacity endpoint is a later addition; until then the panel stays hidden)

function hull2d(points) {
  const p = [...points].sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  const half = (pts) => {
    const h = [];
    for (const q of pts) {
      while (h.length >= 2 && cross(h[h.length - 2], h[h.length - 1], q) <= 0) h.pop();
      h.push(q);
    }
    return h.slice(0, -1);
  };
  return half(p).concat(half(p.reverse()));
}

function findVertices(value) {
  if (Array.isArray(value) && value.length && value.every((v) => Array.isArray(v) && v.length >= 2 && v.every(Number.isFinite))) {
    return value;
  }
  if (value && typeof value === "object") {
    if (value.vertices) return findVertices(value.vertices);
    for (const v of Object.values(value)) {
      const found = findVertices(v);
      if (found) return found;
    }
  }
  return null;
}

// a round tick step: 1, 2 or 5 times a power of ten, about a third of r
function tickStep(r) {
  const raw = r / 3;
  const p = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].map((m) => m * p).find((s) => s >= raw);
}

// The polytope of fully compensable disturbance forces [N] (world axes, at the disturbed arm), projected
// on the x–z plane: axes through F = 0 with ticks in N, labelled F_x and F_z.
function polytopeFigure(vertices, answer) {
  const pts = vertices.map((v) => [v[0], v[v.length - 1]]);
  const hull = hull2d(pts);
  const extent = Math.max(1e-9, ...pts.map((q) => Math.max(Math.abs(q[0]), Math.abs(q[1]))));
  const step = tickStep(extent);
  const r = Math.ceil(extent / step) * step; // the axes end at a tick
  const scale = 80 / r; // N -> drawing units: ±r spans ±80
  const X = (f) => f * scale;
  const Z = (f) => -f * scale;
  // markup of numbers and fixed words only (the arm's name goes in as text, below)
  const parts = [`<line class="axis" x1="${X(-r)}" y1="0" x2="${X(r)}" y2="0"/>`,
    `<line class="axis" x1="0" y1="${Z(-r)}" x2="0" y2="${Z(r)}"/>`];
  for (let v = -r; v <= r + step / 2; v += step) {
    if (Math.abs(v) < step / 2) continue;
    const label = fmt(v, step < 1 ? 1 : 0);
    parts.push(`<line class="tick" x1="${X(v)}" y1="-2" x2="${X(v)}" y2="2"/>`,
      `<text class="tick-label" data-axis="x" x="${X(v)}" y="11" text-anchor="middle">${label}</text>`,
      `<line class="tick" x1="-2" y1="${Z(v)}" x2="2" y2="${Z(v)}"/>`,
      `<text class="tick-label" data-axis="z" x="-4" y="${Z(v) + 3}" text-anchor="end">${label}</text>`);
  }
  parts.push(`<polygon points="${hull.map((q) => `${X(q[0]).toFixed(2)},${Z(q[1]).toFixed(2)}`).join(" ")}"/>`,
    `<text class="axis-label" x="${X(r)}" y="-5" text-anchor="end">Fx [N]</text>`,
    `<text class="axis-label" x="4" y="${Z(r) + 4}">Fz [N]</text>`);
  const plot = el("div", { class: "plot" });
  plot.innerHTML = `<svg viewBox="-125 -105 240 215" role="img" data-unit="N" ` +
    `aria-label="capacity polytope, Fx against Fz [N]">${parts.join("")}</svg>`;
  const arm = answer && answer.disturbed ? ` on ${answer.disturbed}` : "";
  return el("figure", { class: "polytope" }, plot,
    el("figcaption", { class: "note", textContent: `Fully compensable disturbance forces${arm} [N], world axes, ` +
      `projected on x–z; ${vertices.length} vertices, ticks every ${fmt(step, step < 1 ? 1 : 0)} N.` }));
}

function capacity(body) {
  if (state.capacityBusy) return;
  state.capacityBusy = true;
  api("/v1/capacity", body)
    .then((answer) => {
      const target = $("capacity-body");
      target.textContent = "";
      const vertices = answer.polytope && answer.polytope.vertices.length ? answer.polytope.vertices : findVertices(answer);
      if (!vertices) {
        target.append(el("pre", { textContent: JSON.stringify(answer, null, 1).slice(0, 600) }));
        return;
      }
      target.append(polytopeFigure(vertices, answer));
    })
    .catch((error) => {
      $("capacity-body").textContent = "capacity: " + error.message;
    })
    .finally(() => {
      state.capacityBusy = false;
    });
}

// --- the place step: POST /v1/placements for the current request, its q loaded into the request --

function quatRotate(q, v, inverse) {
  // v rotated by the unit quaternion q = (w, x, y, z), or by its inverse
  const [w, x, y, z] = q || [1, 0, 0, 0];
  const n = Math.hypot(w, x, y, z) || 1;
  const [a, b, c, d] = [w / n, (inverse ? -x : x) / n, (inverse ? -y : y) / n, (inverse ? -z : z) / n];
  const R = [[1 - 2 * (c * c + d * d), 2 * (b * c - a * d), 2 * (b * d + a * c)],
    [2 * (b * c + a * d), 1 - 2 * (b * b + d * d), 2 * (c * d - a * b)],
    [2 * (b * d - a * c), 2 * (c * d + a * b), 1 - 2 * (b * b + c * c)]];
  return R.map((row) => row[0] * v[0] + row[1] * v[1] + row[2] * v[2]);
}

// The placement request for `request`: every arm's robot, base and grasp (object axes), no q.
function placementBody(request, answer) {
  const body = structuredClone(request);
  body.arms = request.arms.map((arm, i) => {
    if (!arm.robot) throw new Error(`place: ${armName(arm, i)} has no robot model to place`);
    const out = structuredClone(arm);
    const placedOn = arm.placement || {};
    let grasp = arm.grasp || placedOn.grasp;
    if (!grasp && answer && answer.qp.arms[i]) grasp = quatRotate(request.object_orientation, answer.qp.arms[i].grasp, true);
    if (!grasp) throw new Error(`place: ${armName(arm, i)}: no grasp point (give 'grasp', object axes)`);
    if (!arm.grasp_orientation && placedOn.grasp_orientation) out.grasp_orientation = placedOn.grasp_orientation;
    for (const key of ["q", "jacobian", "bias", "placement"]) delete out[key];
    out.grasp = grasp.map((c) => Math.round(c * 1e9) / 1e9); // nm: below IK's tolerance, readable
    return out;
  });
  return body;
}

function placementText(placed) {
  return placed.arms.map((arm, i) => {
    const p = arm.placement;
    return `${armName(arm, i)}: position error ${fmt(p.position_error * 1e3, 3)} mm, orientation error ` +
      `${fmt(p.orientation_error * 1e3, 3)} mrad, joint-limit margin ${fmt(p.joint_limit_margin, 3)} rad, ` +
      `manipulability ${fmt(p.manipulability, 4)}`;
  });
}

function place() {
  if (state.placing || !state.base) return;
  const report = $("place-report");
  let body;
  try {
    body = placementBody(currentRequest(), window.coopload.lastResponse);
  } catch (error) {
    report.textContent = error.message;
    return;
  }
  state.placing = true;
  $("place").disabled = true;
  report.textContent = "placing…";
  api("/v1/placements", JSON.stringify(body))
    .then((placed) => {
      window.coopload.lastPlacement = { request: body, response: placed };
      report.textContent = "";
      for (const line of placementText(placed)) report.append(el("div", { class: "placed-arm", textContent: line }));
      $("example").value = "";
      setBase(placed);
    })
    .catch((error) => {
      report.textContent = "place: " + error.message;
    })
    .finally(() => {
      state.placing = false;
      $("place").disabled = false;
      document.body.dataset.placements = String(Number(document.body.dataset.placements || 0) + 1);
    });
}

// --- start-up --------------------------------------------------------------------------------

function askToken() {
  $("token-form").hidden = false;
  $("token").focus();
}

async function start() {
  try {
    const [robots, examples] = await Promise.all([api("/v1/robots"), api("/v1/examples")]);
    for (const robot of robots.robots) state.robots[robot.name] = robot;
    state.examples = examples.examples;
    const select = $("example");
    select.textContent = "";
    for (const e of state.examples) select.append(el("option", { value: e.name, textContent: e.name }));
    select.append(el("option", { value: "", textContent: "(pasted request)" }));
    if (examples.default) {
      select.value = examples.default;
      setBase(structuredClone(state.examples.find((e) => e.name === examples.default).request));
    } else {
      select.value = "";
      $("paste").open = true;
    }
    if (state.auth) $("token-form").hidden = true;
    showError("");
  } catch (error) {
    if (error.status === 401) {
      sessionStorage.removeItem(TOKEN_KEY);
      state.token = "";
      showError("the token was refused: enter the service's token");
      askToken();
    } else {
      showError(error.message);
    }
  }
}

async function init() {
  document.body.dataset.busy = "1";
  document.body.dataset.updates = "0";
  const health = await (await fetch("/healthz")).json();
  state.auth = health.auth;
  const spec = await (await fetch("/openapi.json")).json();
  state.capacity = Boolean(spec.paths && spec.paths["/v1/capacity"] && spec.paths["/v1/capacity"].post);
  $("capacity").hidden = !state.capacity;
  state.placements = Boolean(spec.paths && spec.paths["/v1/placements"] && spec.paths["/v1/placements"].post);
  $("place-step").hidden = !state.placements;
  $("place").addEventListener("click", place);

  for (const id of ["magnitude", "azimuth", "elevation"]) {
    $(id).addEventListener("input", (event) => {
      showControls();
      changed(event.timeStamp);
    });
  }
  $("arm").addEventListener("change", (event) => changed(event.timeStamp));
  $("example").addEventListener("change", () => {
    const found = state.examples.find((e) => e.name === $("example").value);
    if (found) setBase(structuredClone(found.request));
    else $("paste").open = true;
  });
  $("apply").addEventListener("click", () => {
    try {
      setBase(JSON.parse($("request-text").value));
      $("example").value = "";
      showError("");
    } catch (error) {
      showError("request: " + error.message);
    }
  });
  $("token-form").addEventListener("submit", (event) => {
    event.preventDefault();
    state.token = $("token").value.trim();
    sessionStorage.setItem(TOKEN_KEY, state.token);
    start();
  });
  if (state.auth && !state.token) {
    // no /v1 call without a token: it could only be refused
    showError("this service needs a bearer token (COOPLOAD_TOKEN): enter it above");
    askToken();
    document.body.dataset.busy = "0";
    return;
  }
  await start();
}

init().catch((error) => showError("start-up failed: " + error.message));
