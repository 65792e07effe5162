"""The map page in a real browser (Debian's Chromium under Playwright), on the demo ``make run`` serves:
the page address the demo prints, two clicks for a personalised route, the path density and its threshold,
a stored trip replayed with the destination posterior changing point by point, the weights in words, and
/docs — with nothing fetched from anywhere but the server. Screenshots are kept in ``test-artifacts/``."""

from __future__ import annotations

import re
from itertools import pairwise

from tests.web.conftest import ARTIFACTS


def _click_at(page, lon: float, lat: float) -> None:
    box = page.locator("#map").bounding_box()
    x, y = page.evaluate(
        "([lat, lon]) => { const p = procab.map.latLngToContainerPoint([lat, lon]); return [p.x, p.y]; }", [lat, lon]
    )
    assert 0 <= x <= box["width"] and 0 <= y <= box["height"], "the point is on the drawn map"
    page.mouse.click(box["x"] + x, box["y"] + y)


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
    page.wait_for_function("document.getElementById('trip-status').textContent.includes('Done')", timeout=90_000)
    assert not page.errors, page.errors


def test_the_docs_load_their_assets_from_the_server(served_demo, page):
    page.goto(f"{served_demo.base}/docs")
    page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
    assert "procab" in page.locator(".swagger-ui .info .title").inner_text()
    page.screenshot(path=str(ARTIFACTS / "docs.png"))
    assert all(url.startswith(served_demo.base) for url in page.requests)
