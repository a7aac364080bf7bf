// The live map's model health: polls GET /models (with the page's API key, in the X-API-Key
// header) and shows, per model version in view, its window of latest accepted fixes (mean NIS,
// share inside the 95 % ellipse) beside what a calibrated model shows and what the bundle
// measured on its test rows. The verdict and its limits are the service's: none live here.
"use strict";

const HEALTH_POLL_MS = 5000;
const healthTable = document.getElementById("models");
const healthBody = healthTable.querySelector("tbody");
const healthLimits = document.getElementById("models-limits");
const VERDICTS = { fits: "fits", drifting: "drifting", too_few_fixes: "too few fixes" };

async function pollModels() {
  const key = sessionStorage.getItem("hynn-api-key");
  try {
    const response = await fetch("models", { headers: key ? { "X-API-Key": key } : {}, cache: "no-store" });
    if (response.ok) renderModels(await response.json());
  } catch (err) {
    // the feed's status already says the server is away; try again at the next poll
  }
  setTimeout(pollModels, HEALTH_POLL_MS);
}

function inView(models) {
  // the models of the sessions on the map (map.js's sessions), else every current version
  const named = new Set([...sessions.values()].map((entry) => entry.info.model_id));
  const shown = models.filter((m) => named.has(m.model_id) || named.has(`${m.model_id}@${m.version}`));
  return shown.length ? shown : models.filter((m) => m.current);
}

function testShares(m) {
  const cover = (m.test_metrics || {}).uncertainty;
  if (!cover || cover.within_1_sigma === undefined) return "–";
  const pct = (v) => (100 * v).toFixed(0);
  return `${pct(cover.within_1_sigma)} / ${pct(cover.within_2_sigma)} % (${pct(cover.expected_1_sigma)} / ${pct(cover.expected_2_sigma)})`;
}

function renderModels(models) {
  const rows = [];
  let limits = null;
  for (const m of inView(models)) {
    const live = m.live_calibration;
    const tr = document.createElement("tr");
    const name = `${m.model_id}@${m.version}`;
    Object.assign(tr.dataset, { model: name, verdict: live ? live.verdict : "none" });
    let cells = [name, "0", "–", "–", testShares(m), "no fixes yet"];
    if (live) {
      limits = live.limits;
      Object.assign(tr.dataset, { fixes: live.fixes, meanNis: live.mean_nis.toFixed(3), inside: live.inside_95.toFixed(3) });
      cells = [
        name, String(live.fixes),
        `${live.mean_nis.toFixed(2)} (${live.limits.expected_mean_nis})`,
        `${(100 * live.inside_95).toFixed(0)} % (${(100 * live.limits.expected_inside_95).toFixed(0)})`,
        testShares(m), VERDICTS[live.verdict] || live.verdict,
      ];
    }
    for (const text of cells) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.append(td);
    }
    tr.title = m.current ? "the version the model id names" : "an older version, serving the sessions pinned to it";
    rows.push(tr);
  }
  healthBody.replaceChildren(...rows);
  healthTable.hidden = rows.length === 0;
  if (limits) {
    const [low, high] = limits.mean_nis_range;
    healthLimits.textContent = `drifting: mean NIS outside [${low}, ${high}] or under ${(100 * limits.min_inside_95).toFixed(0)} % inside, over at least ${limits.min_fixes} fixes`;
  }
  healthLimits.hidden = !limits;
}

pollModels();
