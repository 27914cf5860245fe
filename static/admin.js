// The admin pages' small conveniences; every page works without them.
// - "Add" buttons of the team picker append a group line to the groups text area.
// - "Copy" buttons put an entry link on the clipboard.
// - A team picker's search box (token and game studies) hides the teams it does not match; a metric's
//   heading sorts the teams by it (highest first, again: lowest first).
// - The study form shows the team pickers and the settings of the chosen kind only.
// - The study page's counts table refreshes itself from the counts JSON every few seconds.
// - Its lobby-and-pairs section (games between people) refreshes itself from its fragment.
"use strict";

const COUNTS_EVERY_MS = 5000;

document.addEventListener("click", (event) => {
  const button = event.target.closest("[data-add-group]");
  if (!button) return;
  const area = document.getElementById(button.dataset.target);
  const line = button.dataset.addGroup;
  const lines = area.value.split("\n").filter((l) => l.trim());
  if (!lines.includes(line)) lines.push(line);
  area.value = lines.join("\n");
  area.focus();
});

document.addEventListener("click", async (event) => {
  const button = event.target.closest("[data-copy]");
  if (!button) return;
  const text = document.getElementById(button.dataset.copy).textContent;
  try {
    await navigator.clipboard.writeText(text);
    button.textContent = "Copied";
  } catch {
    button.textContent = "Select the link to copy it";
  }
});

document.addEventListener("input", (event) => {
  const box = event.target.closest("[data-filter]");
  if (!box) return;
  const words = box.value.toLowerCase().split(/\s+/).filter(Boolean);
  for (const row of document.getElementById(box.dataset.filter).tBodies[0].rows) {
    const text = row.textContent.toLowerCase();
    row.hidden = !words.every((word) => text.includes(word));
  }
});

document.addEventListener("click", (event) => {
  const button = event.target.closest("[data-sort]");
  if (!button) return;
  const body = button.closest("table").tBodies[0];
  const column = Number(button.dataset.sort);
  const value = (row) => Number(row.cells[column].dataset.value ?? Number.NEGATIVE_INFINITY);
  const high = button.dataset.order !== "high";
  button.dataset.order = high ? "high" : "low";
  const rows = [...body.rows].sort((a, b) => {
    const [x, y] = high ? [value(b), value(a)] : [value(a), value(b)];
    return (x > y) - (x < y);
  });
  for (const row of rows) body.append(row);
});

function showPickers(form) {
  const kind = form.querySelector('select[name="kind"]');
  if (!kind) return;
  for (const picker of form.querySelectorAll("[data-for-kind]")) {
    picker.hidden = !picker.dataset.forKind.split(" ").includes(kind.value);
  }
}

for (const form of document.querySelectorAll("form")) {
  showPickers(form);
  form.addEventListener("change", (event) => {
    if (event.target.name === "kind") showPickers(form);
  });
}

function percent(value) {
  return value === null ? "–" : `${(100 * value).toFixed(1)}%`;
}

async function refreshCounts(table) {
  const response = await fetch(table.dataset.countsUrl, { credentials: "same-origin" });
  if (!response.ok) throw new Error(`counts: HTTP ${response.status}`);
  const counts = await response.json();
  for (const row of table.querySelectorAll("tr[data-group]")) {
    const group = counts.groups[row.dataset.group];
    if (!group) continue;
    for (const cell of row.querySelectorAll("[data-field]")) {
      const value = group[cell.dataset.field];
      cell.textContent = cell.dataset.field === "accuracy" ? percent(value) : String(value);
    }
  }
  document.getElementById("total-started").textContent = String(counts.participants);
  document.getElementById("total-completed").textContent = String(counts.completed);
  document.getElementById("study-status").textContent = counts.status;
  const stamp = document.getElementById("counts-updated");
  if (stamp) stamp.textContent = `Updated ${new Date().toLocaleTimeString()}.`;
}

const countsTable = document.querySelector("table[data-counts-url]");
if (countsTable) {
  const timer = setInterval(() => {
    refreshCounts(countsTable).catch((error) => {
      console.warn(error); // logged out or the server is gone: stop asking
      clearInterval(timer);
    });
  }, COUNTS_EVERY_MS);
}

async function refreshLiveGames(section) {
  const response = await fetch(section.dataset.liveGamesUrl, { credentials: "same-origin" });
  if (!response.ok) throw new Error(`live games: HTTP ${response.status}`);
  section.innerHTML = await response.text();
  const stamp = document.getElementById("live-updated");
  if (stamp) stamp.textContent = `Updated ${new Date().toLocaleTimeString()}.`;
}

const liveGames = document.querySelector("[data-live-games-url]");
if (liveGames) {
  const timer = setInterval(() => {
    refreshLiveGames(liveGames).catch((error) => {
      console.warn(error); // logged out or the server is gone: stop asking
      clearInterval(timer);
    });
  }, COUNTS_EVERY_MS);
}
