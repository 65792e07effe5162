// procab's map page: the network as the base layer, routes of three profiles, the path density, live and
// replayed trips with their destination posterior, and the driver's weights in words. Everything it shows
// comes from the HTTP API with the key the user gives (kept in this browser only).
"use strict";

const $ = (id) => document.getElementById(id);

// Roads in greys (darker and wider for bigger roads), so that routes, the density and trips keep the colours.
const CLASS_STYLE = {
  motorway: ["#5c636a", 3.2], motorway_link: ["#5c636a", 2.0], trunk: ["#5c636a", 3.0], trunk_link: ["#5c636a", 1.8],
  primary: ["#7b838b", 2.6], primary_link: ["#7b838b", 1.6], secondary: ["#939ba3", 2.2], secondary_link: ["#939ba3", 1.4],
  tertiary: ["#a9b1b9", 1.8], tertiary_link: ["#a9b1b9", 1.2], unclassified: ["#bcc3ca", 1.2], residential: ["#bcc3ca", 1.2],
  road: ["#bcc3ca", 1.0], living_street: ["#d3d8dd", 1.0], service: ["#d3d8dd", 0.8],
};
const OTHER_ROAD = ["#bcc3ca", 1.0];
// The legend's road rows: classes drawn alike share a row, in this order.
const ROAD_ROWS = [
  ["motorway, trunk", ["motorway", "motorway_link", "trunk", "trunk_link"]],
  ["primary", ["primary", "primary_link"]],
  ["secondary", ["secondary", "secondary_link"]],
  ["tertiary", ["tertiary", "tertiary_link"]],
  ["residential, unclassified", ["residential", "unclassified", "road"]],
  ["living street, service", ["living_street", "service"]],
];
const PROFILE_STYLE = {
  personalized: { color: "#1971c2", weight: 6, label: "personalised" },
  fastest: { color: "#e8590c", weight: 4, label: "fastest", dashArray: "8 6" },
  shortest: { color: "#2f9e44", weight: 4, label: "shortest", dashArray: "2 6" },
};
// Alternatives of the chosen profile, each its own colour (none of the profiles', the density's or the roads').
const ALTERNATIVE_COLORS = ["#3bc9db", "#c2255c", "#94d82d", "#212529"];
const TRIP_STYLE = {
  car: "#1d2733", route: "#f783ac", place: "#fd7e14", turn: "#40c057", guess: "#0b7285", truth: "#c92a2a",
};
const PROFILES = ["personalized", "fastest", "shortest"];

const map = L.map("map", { preferCanvas: true, zoomSnap: 0.25, attributionControl: true });
map.attributionControl.setPrefix("procab · Leaflet");
map.setView([41.15, -8.61], 13);
// One canvas per pane, so the drawing order is the panes' (roads under the density under routes under trips).
const panes = ["network", "density", "routes", "trip"];
panes.forEach((name, i) => { map.createPane(name).style.zIndex = String(400 + i * 10); });
const renderers = Object.fromEntries(panes.map((name) => [name, L.canvas({ padding: 0.5, pane: name })]));
const layers = {
  network: L.layerGroup().addTo(map),
  density: L.layerGroup().addTo(map),
  routes: L.layerGroup().addTo(map),
  trip: L.layerGroup().addTo(map),
  markers: L.layerGroup().addTo(map),
};

// What the page knows; exposed for the browser tests (and for the curious, in the console).
const state = {
  key: "", network: null, user: null, origin: null, destination: null, routes: {}, density: null,
  live: null, timer: null, busy: false, updates: 0, posteriors: [], segments: 0,
};
window.procab = { map, layers, state };

// -- the legend: what each colour on the map means, for what is drawn now -----------------------------------
const legend = L.control({ position: "bottomright" });
legend.onAdd = () => {
  const box = L.DomUtil.create("div", "legend-box");
  box.id = "legend";
  L.DomEvent.disableClickPropagation(box);
  L.DomEvent.disableScrollPropagation(box);
  return box;
};
legend.addTo(map);
const legendParts = { roads: "", routes: "", density: "", trip: "" };

function swatch(color, weight, dash) {
  const w = Math.max(1, Math.min(weight, 8));
  return `<svg class="legend-line" width="28" height="10" aria-hidden="true"><line x1="1" y1="5" x2="27" y2="5" stroke="${color}" stroke-width="${w}" stroke-linecap="round"${dash ? ` stroke-dasharray="${dash}"` : ""}/></svg>`;
}
function dot(color, filled = true) {
  return `<svg class="legend-line" width="28" height="12" aria-hidden="true"><circle cx="14" cy="6" r="5" stroke="${filled ? "#fff" : color}" stroke-width="${filled ? 1.5 : 2.5}" fill="${filled ? color : "none"}"/></svg>`;
}
const legendRow = (kind, color, mark, label) => `<div class="legend-row" data-kind="${kind}" data-color="${color}">${mark}<span>${label}</span></div>`;

function setLegend(part, html) {
  legendParts[part] = html;
  const box = $("legend");
  box.innerHTML = Object.values(legendParts).join("");
  box.hidden = !box.innerHTML;
}

function roadLegend(classes) {
  const rows = ROAD_ROWS.filter(([, members]) => members.some((c) => classes.has(c)))
    .map(([label, members]) => { const [color, weight] = CLASS_STYLE[members[0]]; return legendRow("road", color, swatch(color, weight), label); });
  if ([...classes].some((c) => !(c in CLASS_STYLE))) rows.push(legendRow("road", OTHER_ROAD[0], swatch(...OTHER_ROAD), "other roads"));
  return rows.length ? `<h3>Roads</h3>${rows.join("")}` : "";
}

function densityLegend() {
  const ramp = [0, 0.25, 0.5, 0.75, 1].map(heat).join(", ");
  return `<h3>Path density</h3><div class="legend-row" data-kind="density"><div class="ramp" style="background:linear-gradient(to right, ${ramp})"></div></div>`
    + `<div class="ramp-words"><span>rarely visited</span><span>surely</span></div>`;
}

function tripLegend(trip) {
  const rows = [legendRow("trip", TRIP_STYLE.car, swatch(TRIP_STYLE.car, 3), "the trip so far, the car at its end")];
  if (trip.route) rows.push(legendRow("trip", TRIP_STYLE.route, swatch(TRIP_STYLE.route, 4, "6 6"), "predicted rest of the trip"));
  if (trip.destinations.length) rows.push(legendRow("trip", TRIP_STYLE.place, dot(TRIP_STYLE.place), "likely ends (bigger: likelier)"));
  if (trip.next_turns) rows.push(legendRow("trip", TRIP_STYLE.turn, dot(TRIP_STYLE.turn), "next turns (bigger: likelier)"));
  if (trip.best_guess) rows.push(legendRow("trip", TRIP_STYLE.guess, dot(TRIP_STYLE.guess, false), "best single guess of the end"));
  if (state.live && state.live.truth) rows.push(legendRow("trip", TRIP_STYLE.truth, dot(TRIP_STYLE.truth, false), "where the trip really ended"));
  return `<h3>Trip</h3>${rows.join("")}`;
}

function setStatus(text, isError = false) {
  const el = $("status");
  el.textContent = text;
  el.classList.toggle("error", isError);
}

class ApiError extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}

async function api(path, { method = "GET", body } = {}) {
  const headers = { Authorization: `Bearer ${state.key}` };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const response = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  if (!response.ok) {
    let detail = response.statusText;
    try { detail = (await response.json()).detail || detail; } catch (_) { /* not problem+json */ }
    throw new ApiError(response.status, detail);
  }
  return response.status === 204 ? null : response.json();
}

function decodePolyline6(encoded) {
  const out = [];
  let index = 0, lat = 0, lon = 0;
  while (index < encoded.length) {
    for (const which of [0, 1]) {
      let result = 0, shift = 0, byte;
      do { byte = encoded.charCodeAt(index++) - 63; result |= (byte & 0x1f) << shift; shift += 5; } while (byte >= 0x20);
      const delta = result & 1 ? ~(result >> 1) : result >> 1;
      if (which === 0) lat += delta; else lon += delta;
    }
    out.push([lat / 1e6, lon / 1e6]);
  }
  return out;
}

const lonlatToLatLng = ([lon, lat]) => [lat, lon];
const minutes = (s) => (s == null ? "–" : s < 90 ? `${Math.round(s)} s` : `${(s / 60).toFixed(1)} min`);
const km = (m) => (m < 1000 ? `${Math.round(m)} m` : `${(m / 1000).toFixed(2)} km`);
const percent = (p) => (p == null ? "no probability (untrained)" : p < 1e-4 ? "< 0.01 %" : `${(100 * p).toFixed(p < 0.01 ? 2 : 1)} %`);

function heat(v) {
  // expected visits 0 → 1: light orchid → grape → deep purple (no road's, route's or trip's colour)
  const stops = [[0, [229, 153, 247]], [0.5, [156, 54, 181]], [1, [74, 15, 92]]];
  const x = Math.max(0, Math.min(1, v));
  for (let i = 1; i < stops.length; i++) {
    if (x <= stops[i][0]) {
      const [a, ca] = stops[i - 1], [b, cb] = stops[i];
      const t = (x - a) / (b - a);
      return `rgb(${ca.map((c, k) => Math.round(c + t * (cb[k] - c))).join(",")})`;
    }
  }
  return "rgb(74,15,92)";
}

// -- start: key, networks, users ----------------------------------------------------------------------------
function readKey() {
  const match = location.hash.match(/key=([^&]+)/);
  if (match) {
    localStorage.setItem("procab-key", decodeURIComponent(match[1]));
    history.replaceState(null, "", location.pathname + location.search);
  }
  return localStorage.getItem("procab-key") || "";
}

async function start() {
  state.key = $("key").value.trim();
  if (!state.key) { setStatus("Paste an API key (procab demo prints one; procab keys create makes one)."); return; }
  try {
    const { networks } = await api("/v1/networks");
    if (!networks.length) { setStatus("No network is served yet: procab network import …", true); return; }
    $("network").innerHTML = networks.map((n) => `<option value="${n.name}">${n.name} · ${n.segments.toLocaleString()} segments${n.trained ? "" : " · untrained"}</option>`).join("");
    await loadNetwork(networks[0]);
    const { users } = await api("/v1/users?limit=500");
    $("user").innerHTML = users.map((u) => `<option value="${u.user_id}">${u.user_id} · ${u.group} · ${u.trips} trips</option>`).join("");
    if (users.length) await selectUser(users[0].user_id);
  } catch (error) {
    setStatus(error.status === 401 ? `The key was refused: ${error.message}` : error.message, true);
  }
}

async function loadNetwork(network) {
  state.network = network.name;
  setStatus(`Loading the roads of ${network.name}…`);
  const collection = await api(`/v1/networks/${encodeURIComponent(network.name)}/segments?geometry=polyline6`);
  layers.network.clearLayers();
  for (const feature of collection.features) {
    const [color, weight] = CLASS_STYLE[feature.properties.road_class] || OTHER_ROAD;
    L.polyline(decodePolyline6(feature.geometry), { color, weight, renderer: renderers.network, pane: "network", interactive: false })
      .addTo(layers.network);
  }
  state.segments = collection.features.length;
  setLegend("roads", roadLegend(new Set(collection.features.map((f) => f.properties.road_class))));
  const [west, south, east, north] = network.bbox;
  // the whole network beside the legend, so that no road is under it
  const aside = $("legend").offsetWidth + 20;
  map.fitBounds([[south, west], [north, east]], { paddingTopLeft: [10, 10], paddingBottomRight: [aside, 10] });
  document.body.dataset.network = "ready";
  setStatus(`${network.name}: ${state.segments.toLocaleString()} segments. Click an origin, then a destination.`);
}

async function selectUser(user) {
  state.user = user;
  $("user").value = user;
  await Promise.all([loadTrips(), loadWeights()]);
  if (state.origin && state.destination) await computeRoutes();
}

// -- routes ----------------------------------------------------------------------------------------------
function routeQuery(profile, alternatives) {
  const o = state.origin, d = state.destination;
  const params = new URLSearchParams({
    origin: `${o.lng.toFixed(6)},${o.lat.toFixed(6)}`, destination: `${d.lng.toFixed(6)},${d.lat.toFixed(6)}`,
    user_id: state.user, network: state.network, profile, alternatives: String(alternatives),
  });
  return `/v1/routes?${params}`;
}

function placeMarkers() {
  layers.markers.clearLayers();
  if (state.origin) L.circleMarker(state.origin, { radius: 7, color: "#fff", weight: 2, fillColor: "#2b8a3e", fillOpacity: 1, pane: "trip", renderer: renderers.trip }).bindTooltip("origin").addTo(layers.markers);
  if (state.destination) L.circleMarker(state.destination, { radius: 7, color: "#fff", weight: 2, fillColor: "#c92a2a", fillOpacity: 1, pane: "trip", renderer: renderers.trip }).bindTooltip("destination").addTo(layers.markers);
}

map.on("click", (event) => {
  if (!state.network || !state.user) return;
  if (!state.origin || state.destination) {
    state.origin = event.latlng; state.destination = null; state.routes = {}; state.density = null;
    layers.routes.clearLayers(); layers.density.clearLayers(); $("routes").innerHTML = ""; $("density-summary").textContent = "";
    $("routes-note").hidden = true; setLegend("routes", ""); setLegend("density", "");
    $("route-hint").textContent = "Now click the destination.";
    placeMarkers();
  } else {
    state.destination = event.latlng;
    placeMarkers();
    computeRoutes();
  }
});

async function computeRoutes() {
  const chosen = $("profile").value;
  const alternatives = Math.max(1, Math.min(5, Number($("alternatives").value) || 1));
  $("route-hint").textContent = "Routing…";
  const answers = await Promise.allSettled(PROFILES.map((p) => api(routeQuery(p, p === chosen ? alternatives : 1))));
  layers.routes.clearLayers();
  state.routes = {};
  const items = [], legendRows = [];
  let spare = 0;  // the next alternative colour
  // The chosen profile is drawn last, on top.
  const order = PROFILES.filter((p) => p !== chosen).concat([chosen]);
  for (const profile of order) {
    const answer = answers[PROFILES.indexOf(profile)];
    const style = PROFILE_STYLE[profile];
    if (answer.status === "rejected") {
      items.push({ profile, html: `<li class="error" data-profile="${profile}">${style.label}: ${answer.reason.message}</li>` });
      continue;
    }
    const body = answer.value;
    state.routes[profile] = body;
    body.routes.forEach((route, i) => {
      const latlngs = route.geometry.coordinates.map(lonlatToLatLng);
      const alternative = i > 0;
      const color = alternative ? ALTERNATIVE_COLORS[spare++ % ALTERNATIVE_COLORS.length] : style.color;
      const weight = alternative ? 4 : style.weight, dash = alternative ? "10 5" : style.dashArray;
      const name = alternative ? `${style.label}, alternative ${i + 1}` : style.label;
      L.polyline(latlngs, { color, weight, opacity: 0.9, dashArray: dash, renderer: renderers.routes, pane: "routes" })
        .bindTooltip(`${name}: ${percent(route.probability)} chance this driver takes it, ${minutes(route.duration_s)}`)
        .addTo(layers.routes);
      legendRows.push({ profile, i, html: legendRow("route", color, swatch(color, weight, dash), name) });
      items.push({
        profile, i,
        html: `<li data-profile="${profile}" data-rank="${i}" data-color="${color}"><span class="swatch" style="background:${color}"></span><b>${name}</b>: <span class="chance" title="the chance this driver takes this route between the two points">${percent(route.probability)}</span> · ${minutes(route.duration_s)} · ${km(route.distance_m)}</li>`,
      });
    });
  }
  const rank = (p) => (p === chosen ? 0 : 1 + PROFILES.indexOf(p));
  const byRank = (a, b) => rank(a.profile) - rank(b.profile) || a.i - b.i;
  items.sort(byRank);
  legendRows.sort(byRank);
  $("routes").innerHTML = items.map((item) => item.html).join("");
  $("routes-note").hidden = !legendRows.length;
  setLegend("routes", legendRows.length ? `<h3>Routes</h3>${legendRows.map((row) => row.html).join("")}` : "");
  const best = state.routes[chosen];
  if (best) {
    state.origin = L.latLng(lonlatToLatLng(best.waypoints[0].location));
    state.destination = L.latLng(lonlatToLatLng(best.waypoints[1].location));
    placeMarkers();
    const source = best.weights ? `${best.weights.scope} weights` : "no weights";
    $("route-hint").textContent = `From ${source}; durations from ${best.durations.source} times. Click again for a new origin.`;
  } else {
    $("route-hint").textContent = "No route for this profile (see below). Click again for a new origin.";
  }
  document.body.dataset.routes = String(layers.routes.getLayers().length);
  if ($("density-on").checked) await loadDensity();
}

// -- path density ----------------------------------------------------------------------------------------
async function loadDensity() {
  if (!state.origin || !state.destination) return;
  const o = state.origin, d = state.destination;
  const params = new URLSearchParams({
    origin: `${o.lng.toFixed(6)},${o.lat.toFixed(6)}`, destination: `${d.lng.toFixed(6)},${d.lat.toFixed(6)}`,
    user_id: state.user, network: state.network, min_probability: "0.001",
  });
  try {
    state.density = await api(`/v1/path-density?${params}`);
    drawDensity();
  } catch (error) {
    state.density = null;
    layers.density.clearLayers();
    setLegend("density", "");
    $("density-summary").textContent = `No density: ${error.message}`;
  }
}

function drawDensity() {
  layers.density.clearLayers();
  const threshold = Number($("density-threshold").value);
  $("density-threshold-value").textContent = threshold.toFixed(3);
  if (!state.density || !$("density-on").checked) { document.body.dataset.density = "0"; setLegend("density", ""); return; }
  const shown = state.density.features.filter((f) => f.properties.expected_visits >= threshold);
  for (const feature of shown) {
    const v = feature.properties.expected_visits;
    L.polyline(feature.geometry.coordinates.map(lonlatToLatLng), {
      color: heat(v), weight: 3 + 7 * Math.min(v, 1), opacity: 0.8, renderer: renderers.density, pane: "density", interactive: false,
    }).addTo(layers.density);
  }
  document.body.dataset.density = String(shown.length);
  setLegend("density", densityLegend());
  $("density-summary").textContent = `${shown.length} segments this driver passes with probability ≥ ${threshold.toFixed(3)} on the way (light: rarely, dark purple: surely).`;
}

// -- trips: replay a stored one, or watch a live one -------------------------------------------------------
async function loadTrips() {
  const { trips } = await api(`/v1/users/${encodeURIComponent(state.user)}/trips?network=${encodeURIComponent(state.network)}&limit=100`);
  $("trip").innerHTML = trips.map((t) => {
    const when = t.started_at ? new Date(t.started_at * 1000).toISOString().slice(0, 16).replace("T", " ") : "untimed";
    return `<option value="${t.trip_id}">#${t.trip_id} · ${when} · ${km(t.distance_m)}</option>`;
  }).join("");
  $("replay").disabled = trips.length === 0;
}

function stopTrip() {
  if (state.timer) clearInterval(state.timer);
  state.timer = null;
  $("stop").disabled = true;
}

function drawTripState(trip, sent) {
  layers.trip.clearLayers();
  if (sent && sent.length) {
    L.polyline(sent.map(([lon, lat]) => [lat, lon]), { color: TRIP_STYLE.car, weight: 3, opacity: 0.7, renderer: renderers.trip, pane: "trip" }).addTo(layers.trip);
    const [lon, lat] = sent[sent.length - 1];
    L.circleMarker([lat, lon], { radius: 6, color: "#fff", weight: 2, fillColor: TRIP_STYLE.car, fillOpacity: 1, pane: "trip", renderer: renderers.trip }).bindTooltip("the car").addTo(layers.trip);
  }
  if (trip.route) {
    L.polyline(trip.route.geometry.coordinates.map(lonlatToLatLng), { color: TRIP_STYLE.route, weight: 4, dashArray: "6 6", renderer: renderers.trip, pane: "trip" })
      .bindTooltip(`predicted remaining route: ${km(trip.route.distance_m)}, ${minutes(trip.route.duration_s)}`).addTo(layers.trip);
  }
  if (state.live && state.live.truth) {
    const [lon, lat] = state.live.truth;
    L.circleMarker([lat, lon], { radius: 5, color: TRIP_STYLE.truth, weight: 2, fill: false, pane: "trip", renderer: renderers.trip }).bindTooltip("where this trip really ended").addTo(layers.trip);
  }
  trip.destinations.forEach((place, i) => {
    const [lon, lat] = place.location;
    L.circleMarker([lat, lon], {
      radius: 5 + 28 * Math.sqrt(place.probability), color: TRIP_STYLE.place, weight: 1.5, fillColor: TRIP_STYLE.place, fillOpacity: 0.35, pane: "trip", renderer: renderers.trip,
    }).bindTooltip(`${i + 1}. ${percent(place.probability)}`, { permanent: i < 3, direction: "auto", className: "place-label" }).addTo(layers.trip);
  });
  if (trip.next_turns) {
    trip.next_turns.turns.filter((turn) => turn.probability >= 0.05).forEach((turn) => {
      const [lon, lat] = turn.location;
      L.circleMarker([lat, lon], { radius: 3 + 9 * turn.probability, color: TRIP_STYLE.turn, weight: 2, fillColor: TRIP_STYLE.turn, fillOpacity: 0.6, pane: "trip", renderer: renderers.trip })
        .bindTooltip(`next turn: ${percent(turn.probability)}`).addTo(layers.trip);
    });
  }
  if (trip.best_guess) {
    const [lon, lat] = trip.best_guess;
    L.circleMarker([lat, lon], { radius: 8, color: TRIP_STYLE.guess, weight: 3, fill: false, pane: "trip", renderer: renderers.trip })
      .bindTooltip("best single guess: the one point closest on average to where the trip ends").addTo(layers.trip);
  }
  setLegend("trip", tripLegend(trip));
  $("places-note").hidden = !trip.destinations.length;
  $("places").innerHTML = trip.destinations.map((place) => `<li><span class="chance" title="the chance the trip ends at this place">${percent(place.probability)}</span>${place.remaining_s != null ? ` · ${minutes(place.remaining_s)} away` : ""}</li>`).join("");
  state.updates += 1;
  state.posteriors.push(trip.destinations.map((place) => place.probability));
  document.body.dataset.updates = String(state.updates);
}

function clearRoutes() {
  layers.routes.clearLayers(); layers.density.clearLayers(); layers.markers.clearLayers();
  state.origin = null; state.destination = null; state.routes = {}; state.density = null;
  $("routes").innerHTML = ""; $("routes-note").hidden = true; $("density-summary").textContent = "";
  document.body.dataset.density = "0";
  setLegend("routes", ""); setLegend("density", "");
}

async function replay() {
  stopTrip();
  const tripId = $("trip").value;
  if (!tripId) return;
  const trip = await api(`/v1/users/${encodeURIComponent(state.user)}/trips/${tripId}`);
  let points = trip.coordinates.filter((p) => p[2] !== null);
  if (points.length < 2) {  // a trip stored without its fixes: drive its matched path every 5 s
    points = trip.geometry.coordinates.map(([lon, lat], i) => [lon, lat, 1.8e9 + 5 * i]);
  }
  const updates = Math.min(40, points.length);
  const created = await api("/v1/trips", { method: "POST", body: { user_id: state.user, network: state.network } });
  state.live = { id: created.trip_id, points, next: 0, updates, truth: points[points.length - 1] };
  clearRoutes();
  state.posteriors = [];
  $("stop").disabled = false;
  $("trip-status").textContent = `Replaying trip #${tripId} as live trip ${created.trip_id}…`;
  state.timer = setInterval(tick, 350);
}

async function tick() {
  const live = state.live;
  if (!live || state.busy) return;
  state.busy = true;
  try {
    if (live.next >= live.points.length) {
      stopTrip();
      await api(`/v1/trips/${live.id}/end`, { method: "POST", body: { keep: false } });
      $("trip-status").textContent += " Done (not stored).";
      return;
    }
    const upto = Math.min(live.points.length, live.next + Math.ceil(live.points.length / live.updates));
    const batch = live.points.slice(live.next, upto).map(([lon, lat, t], i) => ({ seq: live.next + i, lon, lat, t }));
    const answer = await api(`/v1/trips/${live.id}/points`, { method: "POST", body: { points: batch, k: 5 } });
    live.next = upto;
    drawTripState(answer, live.points.slice(0, upto));
    const ending = answer.ending_soon ? ` Ends within ${km(answer.ending_soon.within_m)}: ${percent(answer.ending_soon.probability)}.` : "";
    $("trip-status").textContent = `Point ${upto} of ${live.points.length}; top place ${percent(answer.destinations[0] && answer.destinations[0].probability)}.${ending}`;
  } catch (error) {
    stopTrip();
    $("trip-status").textContent = `Stopped: ${error.message}`;
  } finally {
    state.busy = false;
  }
}

async function watch() {
  stopTrip();
  const id = $("live-id").value.trim();
  if (!id) return;
  state.live = { id, truth: null };
  clearRoutes();
  state.posteriors = [];
  $("stop").disabled = false;
  const poll = async () => {
    if (state.busy) return;
    state.busy = true;
    try {
      const trip = await api(`/v1/trips/${encodeURIComponent(id)}`);
      drawTripState(trip, []);
      $("trip-status").textContent = `Live trip ${id}: ${trip.points} points, ${trip.status}.`;
      if (trip.status !== "active") stopTrip();
    } catch (error) {
      stopTrip();
      $("trip-status").textContent = `Stopped: ${error.message}`;
    } finally {
      state.busy = false;
    }
  };
  await poll();
  if (state.live && $("stop").disabled === false) state.timer = setInterval(poll, 1500);
}

// -- weights in words ------------------------------------------------------------------------------------
async function loadWeights() {
  const chart = $("weights-chart");
  try {
    const body = await api(`/v1/users/${encodeURIComponent(state.user)}/weights?network=${encodeURIComponent(state.network)}`);
    $("weights-source").textContent = `Served from ${body.weights.scope} weights (row ${body.weights.id}); grey: the population (row ${body.population_id}). Seconds of driving each is worth.`;
    const rows = body.features.filter((f) => f.feature !== "time_min");
    const value = (f, who) => (who === "user" ? (f.seconds ?? f.theta) : (f.population_seconds ?? f.population_theta));
    const scale = Math.max(1, ...rows.map((f) => Math.max(Math.abs(value(f, "user")), Math.abs(value(f, "population")))));
    rows.sort((a, b) => Math.abs(value(b, "user")) - Math.abs(value(a, "user")));
    const bar = (v, who) => {
      const width = (50 * Math.min(Math.abs(v), scale)) / scale;
      const left = v >= 0 ? 50 : 50 - width;
      return `<div class="bar ${who}" style="left:${left}%;width:${width}%"></div>`;
    };
    chart.innerHTML = `<div class="legend">← prefers · avoids → (±${Math.round(scale)} s)</div>` + rows.map((f) =>
      `<div class="weights-row" data-feature="${f.feature}"><span>${f.words}</span><div class="bars">${bar(value(f, "user"), "user")}${bar(value(f, "population"), "population")}</div></div>`,
    ).join("");
  } catch (error) {
    chart.innerHTML = "";
    $("weights-source").textContent = error.status === 404 ? "No trained weights yet (procab train)." : error.message;
  }
}

// -- wiring ----------------------------------------------------------------------------------------------
$("key").value = readKey();
$("key").addEventListener("change", () => { localStorage.setItem("procab-key", $("key").value.trim()); start(); });
$("network").addEventListener("change", async () => {
  const { networks } = await api("/v1/networks");
  const chosen = networks.find((n) => n.name === $("network").value);
  if (chosen) { await loadNetwork(chosen); if (state.user) await selectUser(state.user); }
});
$("user").addEventListener("change", () => selectUser($("user").value));
$("profile").addEventListener("change", () => { if (state.destination) computeRoutes(); });
$("alternatives").addEventListener("change", () => { if (state.destination) computeRoutes(); });
$("density-on").addEventListener("change", () => (state.density ? drawDensity() : loadDensity()));
$("density-threshold").addEventListener("input", drawDensity);
$("replay").addEventListener("click", () => replay().catch((error) => { $("trip-status").textContent = error.message; }));
$("stop").addEventListener("click", stopTrip);
$("watch").addEventListener("click", () => watch());
start();
