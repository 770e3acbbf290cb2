"""Check the built documentation site in a real headless Chromium (Debian's, via Selenium).

First, without a browser: every public name of both packages (each module's ``__all__``,
read from the source) has a rendered API entry (an element with ``id="module.name"``).
Then it serves ``SITE_DIR`` on a local port and, for the landing page, one API page and one
results page, checks that the page renders (its heading is there, no browser console
errors), and that the search box finds ``MBPO``. A screenshot of each page goes to
``SITE_DIR/_check/``. Exits non-zero with a message on the first failure.

Usage::

    mkdocs build --strict && python docs/check_site.py site
"""

from __future__ import annotations

import argparse
import ast
import functools
import http.server
import shutil
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("torchrl_mbrl", "sb3_mbrl")
# private helpers with an __all__ of their own, documented through the names they serve, and
# old module paths kept as aliases (their names are documented where they are defined)
UNDOCUMENTED_MODULES = {"torchrl_mbrl._common.lazy", "torchrl_mbrl.value", "sb3_mbrl.value"}

PAGES = {
    "landing": ("", "torchrl_mbrl / sb3_mbrl"),
    "api": ("reference/sb3_mbrl/", "sb3_mbrl (MBPO)"),
    "results": ("results/pets/", "PETS results"),
}


def public_names(root: Path = ROOT) -> dict[str, list[str]]:
    """``{module: its __all__}`` for every module of both packages that defines one, read
    statically (nothing is imported). Packages' ``__init__`` re-exports are left out: they
    are the defining modules' objects."""
    out: dict[str, list[str]] = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            if path.name == "__init__.py":
                continue
            module = ".".join(path.relative_to(root).with_suffix("").parts)
            if module in UNDOCUMENTED_MODULES:
                continue
            for node in ast.parse(path.read_text(encoding="utf-8")).body:
                targets = getattr(node, "targets", None) or [getattr(node, "target", None)]
                if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
                    out[module] = [n for n in ast.literal_eval(node.value) if n != "__version__"]
    return out


def missing_reference_entries(site: Path) -> list[str]:
    """Public names without an ``id="module.name"`` element anywhere in ``site/reference``."""
    html = "\n".join(
        p.read_text(encoding="utf-8") for p in (site / "reference").rglob("index.html")
    )
    return [
        f"{module}.{name}"
        for module, names in public_names().items()
        for name in names
        if f'id="{module}.{name}"' not in html
    ]


def _browser(chromium: str, chromedriver: str):  # -> selenium WebDriver
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for flag in (
        "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--disable-dev-shm-usage", "--window-size=1280,900",
    ):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(chromedriver), options=opts)


def _serve(site: Path) -> tuple[http.server.ThreadingHTTPServer, str]:
    handler = functools.partial(_QuietHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}/"


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


def check_site(site: Path, chromium: str, chromedriver: str) -> list[Path]:
    """Run the checks; returns the screenshots' paths. Raises ``AssertionError`` on failure."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    if not (site / "index.html").exists():
        raise AssertionError(f"{site} has no index.html: build the site first (mkdocs build).")
    missing = missing_reference_entries(site)
    assert not missing, f"public names without an API reference entry: {missing}"
    shots = site / "_check"
    shots.mkdir(exist_ok=True)
    server, base = _serve(site)
    driver = _browser(chromium, chromedriver)
    out = []
    try:
        for name, (path, heading) in PAGES.items():
            driver.get(base + path)
            WebDriverWait(driver, 20).until(ec.presence_of_element_located((By.TAG_NAME, "h1")))
            h1 = driver.find_element(By.TAG_NAME, "h1").text.strip().rstrip("¶").strip()
            assert h1 == heading, f"{name} page {path!r}: heading {h1!r}, expected {heading!r}"
            body = driver.find_element(By.TAG_NAME, "article").text
            assert len(body) > 200, f"{name} page {path!r} rendered almost nothing: {body!r}"
            if name == "api":
                entries = driver.find_elements(By.CSS_SELECTOR, "[id='sb3_mbrl.mbpo.mbpo.MBPO']")
                assert entries, "API page has no rendered entry for sb3_mbrl.mbpo.mbpo.MBPO"
            if name == "results":
                imgs = driver.find_elements(By.CSS_SELECTOR, "article img")
                assert imgs, "results page shows no learning-curve image"
                for img in imgs:
                    w = driver.execute_script("return arguments[0].naturalWidth", img)
                    assert w and w > 0, f"image {img.get_attribute('src')} did not load"
            errors = [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]
            assert not errors, f"{name} page {path!r}: console errors {errors}"
            shot = shots / f"{name}.png"
            driver.save_screenshot(str(shot))
            out.append(shot)
        # the search box (Material's lunr index, built in a web worker) finds MBPO
        driver.get(base)
        box = WebDriverWait(driver, 20).until(
            ec.element_to_be_clickable((By.CSS_SELECTOR, "input.md-search__input"))
        )
        box.click()
        box.send_keys("MBPO")
        box.send_keys(Keys.SPACE)
        WebDriverWait(driver, 30).until(
            lambda d: d.find_elements(By.CSS_SELECTOR, ".md-search-result__item")
        )
        hits = driver.find_elements(By.CSS_SELECTOR, ".md-search-result__item")
        assert any("MBPO" in h.text for h in hits), "search for MBPO found nothing with MBPO"
        shot = shots / "search.png"
        driver.save_screenshot(str(shot))
        out.append(shot)
        errors = [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]
        assert not errors, f"search: console errors {errors}"
    finally:
        driver.quit()
        server.shutdown()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("site", nargs="?", default="site", help="the built site (default: site)")
    p.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    p.add_argument("--chromedriver",
                   default=shutil.which("chromedriver") or "/usr/bin/chromedriver")
    args = p.parse_args(argv)
    from selenium.common.exceptions import WebDriverException

    try:
        shots = check_site(Path(args.site), args.chromium, args.chromedriver)
    except (AssertionError, WebDriverException) as err:
        print(f"site check FAILED: {err}", file=sys.stderr)
        return 1
    print("site check passed; screenshots: " + ", ".join(str(s) for s in shots))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
