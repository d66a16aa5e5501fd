// tests/test_export_viewers.py: validate GLBs with the Khronos glTF validator, render views of them in
// three.js in Debian's Chromium (Playwright, a new empty user data dir), print the results as JSON.
// usage: node render_glb.cjs SPEC.json   (SPEC: {modules, chromium, args, url, validate: [files], views: [...]})
const fs = require('fs');
const os = require('os');
const path = require('path');
const spec = JSON.parse(fs.readFileSync(process.argv[2], 'utf8'));
const req = (name) => require(path.join(spec.modules, name));

(async () => {
  const result = {validation: {}, views: []};
  const validator = req('gltf-validator');
  for (const file of spec.validate) {
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {maxIssues: 50});
    result.validation[file] = {version: report.validatorVersion, issues: report.issues};
  }
  const { chromium } = req('playwright-core');
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), 'bore-chromium-'));
  const context = await chromium.launchPersistentContext(profile, {executablePath: spec.chromium, headless: true,
                                                                   args: spec.args, timeout: 60000});
  try {
    const page = await context.newPage();
    const logs = [];
    page.on('console', (m) => logs.push(m.text()));
    page.on('pageerror', (e) => logs.push(String(e)));
    await page.goto(spec.url, {timeout: 60000});
    await page.waitForFunction(() => window.ready === true, null, {timeout: 60000});
    for (const view of spec.views) result.views.push(await page.evaluate((v) => window.renderView(v), view));
    result.logs = logs;
  } finally {
    await context.close();
    fs.rmSync(profile, {recursive: true, force: true});
  }
  process.stdout.write(JSON.stringify(result));
})().catch((e) => { process.stderr.write(String(e && e.stack || e) + '\n'); process.exit(1); });
