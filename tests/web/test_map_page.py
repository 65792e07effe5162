"""The map page in a real browser (Debian's Chromium under Playwright), on the demo ``make run`` serves:
the page address the demo prints, two clicks for a personalised route, the path density and its threshold,
a legend for what is drawn (roads by class, every route in its own colour, the density's ramp, the trip),
the probabilities explained, menus whose text fits, a stored trip replayed with the destination posterior
changing point by point, the weights in words, and /docs with its Authorize button and request examples —
with nothing fetched from anywhere but the server. Screenshots are kept in ``test-artifacts/``."""

from __future__ import annotations

import math
import re
from itertools import combinations, pairwise

from tests.web.conftest import ARTIFACTS


def _click_at(page, lon: float, lat: float) -> None:
    box = page.locator("#map").bounding_box()
    x, y = page.evaluate(
        "([lat, lon]) => { const p = procab.map.latLngToContainerPoint([lat, lon]); return [p.x, p.y]; }", [lat, lon]
    )
    assert 0 <= x <= box["width"] and 0 <= y <= box["height"], "the point is on the drawn map"
    page.mouse.click(box["x"] + x, box["y"] + y)


def _rgb(color: str) -> tuple[int, ...]:
    """A CSS colour as drawn by the page (#rrggbb or rgb(r,g,b)) as its three channels."""
    if color.startswith("#"):
        return tuple(int(color[i : i + 2], 16) for i in (1, 3, 5))
    return tuple(int(v) for v in re.findall(r"\d+", color)[:3])


#: the least RGB distance between two things the map draws in different meanings
DISTINCT = 50.0

DRAWN_COLOURS = """(name) => [...new Set(procab.layers[name].getLayers().map((layer) => layer.options.color))]"""
LEGEND_COLOURS = """(kind) => [...document.querySelectorAll(`#legend .legend-row[data-kind='${kind}']`)]
    .map((row) => row.dataset.color)"""
TEXT_FITS = """(id) => {
    const select = document.getElementById(id);
    const style = getComputedStyle(select);
    const context = document.createElement('canvas').getContext('2d');
    context.font = `${style.fontWeight} ${style.fontSize} ${style.fontFamily}`;
    const widest = Math.max(...[...select.options].map((option) => context.measureText(option.text).width));
    return [widest, select.clientWidth];
}"""
ARROW_AND_PADDING_PX = 28


def _assert_menus_fit(page, *ids: str) -> None:
    for name in ids:
        widest, width = page.evaluate(TEXT_FITS, name)
        assert widest + ARROW_AND_PADDING_PX <= width, f"#{name}: text {widest:.0f} px in a {width} px menu"


def test_the_printed_address_shows_the_city_and_two_clicks_give_a_personalised_route(served_demo, page):
    page.goto(served_demo.page_address)
    page.wait_for_function("document.body.dataset.network === 'ready'", timeout=30_000)
    segments = page.evaluate("procab.state.segments")
    assert segments > 3000, "the demo city's roads are the base layer"
    assert "#key=" not in page.url, "the key leaves the address bar once stored"
    page.screenshot(path=str(ARTIFACTS / "map-network.png"))

    _click_at(page, *served_demo.origin)
    _click_at(page, *served_demo.destination)
    page.wait_for_function("Number(document.body.dataset.routes || 0) >= 3", timeout=30_000)
    items = page.locator("#routes li")
    first = items.nth(0)
    assert first.get_attribute("data-profile") == "personalized" and first.get_attribute("data-rank") == "0"
    assert re.search(r"[\d.]+ % · [\d.]+ (min|s) · [\d.]+ k?m", first.inner_text()), first.inner_text()
    profiles = {items.nth(i).get_attribute("data-profile") for i in range(items.count())}
    assert profiles == {"personalized", "fastest", "shortest"}
    assert not page.locator("#routes li.error").count()

    page.wait_for_function("Number(document.body.dataset.density || 0) > 0", timeout=30_000)
    many = int(page.evaluate("document.body.dataset.density"))
    page.screenshot(path=str(ARTIFACTS / "map-route-density.png"))

    # the legend names what is drawn: each road colour, each route, the density's ramp
    roads, routes, density = (page.evaluate(DRAWN_COLOURS, name) for name in ("network", "routes", "density"))
    assert set(page.evaluate(LEGEND_COLOURS, "road")) == set(roads), "a legend row for each road class drawn"
    assert len(routes) == page.locator("#routes li").count() >= 3, "every route in a colour of its own"
    assert page.evaluate(LEGEND_COLOURS, "route") == [
        items.nth(i).get_attribute("data-color") for i in range(items.count())
    ], "the legend lists the routes as the panel does"
    assert page.locator("#legend .legend-row[data-kind='density'] .ramp").count() == 1
    for a, b in combinations(routes, 2):
        assert math.dist(_rgb(a), _rgb(b)) >= DISTINCT, f"routes {a} and {b} look alike"
    for route in routes:
        for other in roads + density:
            assert math.dist(_rgb(route), _rgb(other)) >= DISTINCT, f"route {route} looks like {other}"
    for shade in density:
        for road in roads:
            assert math.dist(_rgb(shade), _rgb(road)) >= DISTINCT, f"density {shade} looks like road {road}"
    map_box, legend_box = page.locator("#map").bounding_box(), page.locator("#legend").bounding_box()
    assert legend_box["x"] >= map_box["x"] and legend_box["y"] >= map_box["y"]
    assert legend_box["x"] + legend_box["width"] <= map_box["x"] + map_box["width"] + 1
    assert legend_box["y"] + legend_box["height"] <= map_box["y"] + map_box["height"] + 1, "the legend fits the map"

    # the probabilities say what they are; the menus show their whole text
    note = page.locator("#routes-note")
    assert note.is_visible() and "chance" in note.inner_text() and "%" in note.inner_text()
    assert "chance" in (first.locator(".chance").get_attribute("title") or "")
    _assert_menus_fit(page, "network", "user", "trip")
    raise_threshold = """() => {
        const slider = document.getElementById('density-threshold');
        slider.value = '0.3';
        slider.dispatchEvent(new Event('input'));
    }"""
    page.evaluate(raise_threshold)
    few = int(page.evaluate("document.body.dataset.density"))
    assert 0 < few < many, "a higher threshold shows fewer segments"

    rows = page.locator(".weights-row")
    assert rows.count() >= 20
    words = page.locator("#weights-chart").inner_text()
    assert "avoids" in words and " s " in words
    assert not page.errors, page.errors
    assert all(url.startswith(served_demo.base) for url in page.requests), [
        u for u in page.requests if not u.startswith(served_demo.base)
    ]


def test_a_replayed_trip_updates_the_destination_posterior_point_by_point(served_demo, page):
    page.goto(served_demo.page_address)
    page.wait_for_function("document.body.dataset.network === 'ready'", timeout=30_000)
    page.wait_for_function("document.getElementById('trip').options.length > 0", timeout=30_000)
    page.click("#replay")
    page.wait_for_function("procab.state.updates >= 6", timeout=60_000)
    page.screenshot(path=str(ARTIFACTS / "map-live-trip.png"))
    posteriors = page.evaluate("procab.state.posteriors")
    assert all(len(p) >= 1 for p in posteriors)
    assert any(a != b for a, b in pairwise(posteriors)), "the posterior changes as points arrive"
    assert page.locator("#places li").count() >= 3
    assert page.locator("#places-note").is_visible() and "chance" in page.locator("#places-note").inner_text()
    trip_rows = page.locator("#legend .legend-row[data-kind='trip']")
    assert trip_rows.count() >= 3, "the legend explains the car, its likely ends and the best guess"
    assert "likely ends" in page.locator("#legend").inner_text()
    assert not page.locator("#legend .legend-row[data-kind='route']").count(), "routes left with the replay"
    page.wait_for_function("document.getElementById('trip-status').textContent.includes('Done')", timeout=90_000)
    assert not page.errors, page.errors


def test_the_docs_offer_authorize_and_an_example_body_and_load_from_the_server(served_demo, page):
    page.goto(f"{served_demo.base}/docs")
    page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
    assert "procab" in page.locator(".swagger-ui .info .title").inner_text()
    authorize = page.locator(".swagger-ui .auth-wrapper button.authorize")
    assert authorize.is_visible(), "the bearer scheme gives /docs its Authorize button"
    page.screenshot(path=str(ARTIFACTS / "docs.png"))

    authorize.click()
    dialog = page.locator(".swagger-ui .dialog-ux .modal-ux")
    dialog.wait_for(timeout=10_000)
    assert "bearer" in dialog.inner_text().lower()
    page.screenshot(path=str(ARTIFACTS / "docs-authorize.png"))
    page.locator(".swagger-ui .dialog-ux .close-modal").click()

    predict = page.locator(".opblock-post").filter(has=page.locator("[data-path='/v1/destinations/predict']"))
    predict.locator(".opblock-summary").first.click()
    example = predict.locator(".opblock-section-request-body .highlight-code, .opblock-section-request-body .example")
    example.first.wait_for(timeout=10_000)
    text = example.first.inner_text()
    assert '"points"' in text and '"user_id"' in text, text[:300]
    example.first.scroll_into_view_if_needed()
    page.screenshot(path=str(ARTIFACTS / "docs-example.png"))
    assert all(url.startswith(served_demo.base) for url in page.requests)
