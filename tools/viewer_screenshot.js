// A screenshot of the Rerun web viewer in headless Chromium (the check behind docs/viewer_demo.png).
//
//   .venv/bin/pme-sfm view outputs/demo/result --scene outputs/demo/scene --serve --port 9090   # prints the address
//   apt-get install -y chromium; npm install --prefix /tmp/pw playwright-core@1
//   NODE_PATH=/tmp/pw/node_modules node tools/viewer_screenshot.js 'ADDRESS' /tmp/viewer.png 25000
//
// Arguments: the address `--serve` printed, the PNG to write, how long to wait (ms) for the viewer to load and
// render (WebGL on the CPU is slow), then any extra Chromium flags. Headless Chromium has no WebGPU adapter
// here; the viewer falls back to WebGL 2 on SwiftShader, which renders everything.
const { chromium } = require('playwright-core');

(async () => {
  const [url, out, wait = '25000', ...flags] = process.argv.slice(2);
  if (!url || !out) {
    console.error('usage: node tools/viewer_screenshot.js ADDRESS OUT.png [WAIT_MS] [CHROMIUM_FLAGS...]');
    process.exit(2);
  }
  const browser = await chromium.launch({ executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
                                          headless: true, args: ['--no-sandbox', ...flags] });
  const page = await browser.newPage({ viewport: { width: 1600, height: 900 } });
  page.on('console', (m) => { if (/adapter|rasterizer|panic/i.test(m.text())) console.log(m.text().slice(0, 200)); });
  await page.goto(url);
  await page.waitForTimeout(parseInt(wait, 10));
  await page.screenshot({ path: out });
  await browser.close();
})();
