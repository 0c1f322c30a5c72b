// Drives the viewer page at BASE in headless Chromium as a person would: pastes the API key,
// opens a succeeded job, checks that the model, the box and ground toggles, the mask strip
// and the download links work, uploads VIDEO and watches the upload's progress, and saves a
// screenshot of the page into OUT.
//
//   node viewer-check.mjs BASE KEY JOB_ID VIDEO OUT
//
// Prints a JSON summary on stdout; exits non-zero with the reason when something fails.
import puppeteer from 'puppeteer-core';
import { existsSync } from 'node:fs';
import { join } from 'node:path';

const [base, key, jobId, video, out] = process.argv.slice(2);
if (!out) {
  console.error('usage: node viewer-check.mjs BASE KEY JOB_ID VIDEO OUT');
  process.exit(2);
}
const executablePath = process.env.CHROMIUM
  || ['/usr/bin/chromium', '/usr/bin/chromium-browser'].find(existsSync);
if (!executablePath) {
  console.error('chromium not found: run scripts/setup.sh (Debian package chromium) or set CHROMIUM');
  process.exit(1);
}

const browser = await puppeteer.launch({
  executablePath,
  headless: true,
  args: ['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--window-size=1400,1000'],
  defaultViewport: { width: 1400, height: 1000 },
});
const problems = [];
const summary = {};
try {
  const page = await browser.newPage();
  page.on('pageerror', (err) => problems.push(`page error: ${err.message}`));
  page.on('console', (msg) => { if (msg.type() === 'error') problems.push(`console: ${msg.text()}`); });
  page.on('requestfailed', (req) => {
    if (!req.url().includes('/events')) problems.push(`request failed: ${req.url()} ${req.failure()?.errorText}`);
  });
  page.on('response', (res) => { if (res.status() >= 400) problems.push(`${res.status()} for ${res.url()}`); });

  await page.goto(`${base}/`, { waitUntil: 'networkidle0' });
  summary.prompt = await page.$eval('#key-state', (e) => e.textContent);
  await page.type('#key', key);
  await page.click('#key-form button');
  await page.waitForSelector(`#jobs li[data-id="${jobId}"]`, { timeout: 20000 });
  summary.key_kept = await page.evaluate(() => sessionStorage.getItem('autorecon.key') !== null);
  summary.key_field_cleared = await page.$eval('#key', (e) => e.value === '');

  await page.click(`#jobs li[data-id="${jobId}"]`);
  await page.waitForSelector('#viewport[data-loaded]', { timeout: 60000 });
  summary.model = await page.$eval('#viewport', (e) => e.dataset.loaded);
  summary.triangles = Number(await page.$eval('#viewport', (e) => e.dataset.triangles || 0));
  summary.state = await page.$eval('#job-state', (e) => e.textContent);
  summary.progress = await page.$eval('#job-progress', (e) => e.value);

  // The 3D view draws something other than its background, and the toggles change it.
  const canvasPixels = () => page.$eval('#viewport canvas', (canvas) => {
    const copy = document.createElement('canvas');
    copy.width = 160; copy.height = 120;
    const ctx = copy.getContext('2d');
    ctx.drawImage(canvas, 0, 0, 160, 120);
    const data = ctx.getImageData(0, 0, 160, 120).data;
    let differing = 0;
    for (let i = 0; i < data.length; i += 4) {
      if (Math.abs(data[i] - 0xdd) + Math.abs(data[i + 1] - 0xe2) + Math.abs(data[i + 2] - 0xe8) > 24) differing++;
    }
    return { differing, hash: Array.from(data.filter((_, i) => i % 97 === 0)).join(',') };
  });
  const shown = await canvasPixels();
  summary.model_pixels = shown.differing;
  await page.click('#show-box');
  await page.click('#show-ground');
  const bare = await canvasPixels();
  summary.toggles_change_the_view = bare.hash !== shown.hash;
  summary.model_pixels_without_box_and_ground = bare.differing;
  await page.click('#show-box');
  await page.click('#show-ground');

  // The mask strip scrubs through the frames.
  const masks = await page.$eval('#mask-scrub', (e) => Number(e.max) + 1);
  summary.masks = masks;
  await page.$eval('#mask-scrub', (e) => { e.value = String(Math.min(3, Number(e.max))); e.dispatchEvent(new Event('input')); });
  await page.waitForFunction(() => {
    const mask = document.getElementById('mask-image');
    const frame = document.getElementById('frame-image');
    return mask.complete && mask.naturalWidth > 0 && frame.complete && frame.naturalWidth > 0;
  }, { timeout: 20000 });
  summary.mask_shown = await page.$eval('#mask-label', (e) => e.textContent);

  const links = await page.$$eval('#downloads a', (as) => as.map((a) => ({ name: a.textContent, href: a.href })));
  summary.downloads = links.map((l) => l.name);
  const glb = links.find((l) => l.name === 'mesh.glb');
  summary.glb_link_signed = Boolean(glb && glb.href.includes('signature='));
  await page.screenshot({ path: join(out, 'viewer.png') });

  // An upload shows its progress and opens the new job.
  const input = await page.$('#video');
  await input.uploadFile(video);
  await page.select('#preset', 'preview');
  await page.click('#upload');
  await page.waitForFunction(() => document.getElementById('upload-state').textContent.includes('created'), { timeout: 60000 });
  summary.upload_progress = await page.$eval('#upload-progress', (e) => e.value);
  summary.upload_state = await page.$eval('#upload-state', (e) => e.textContent);
  await page.waitForFunction((old) => {
    const title = document.getElementById('job-title').textContent;
    return title && !title.includes(old);
  }, { timeout: 20000 }, jobId);
  summary.new_job_state = await page.$eval('#job-state', (e) => e.textContent);
  summary.jobs_listed = await page.$$eval('#jobs li', (lis) => lis.length);
  // Its live progress moves as the worker takes it on.
  await page.waitForFunction(() => Number(document.getElementById('job-progress').value) > 0
    && document.getElementById('job-stage').textContent !== '', { timeout: 90000 });
  summary.live_stage = await page.$eval('#job-stage', (e) => e.textContent);
  summary.live_progress = await page.$eval('#job-progress', (e) => Number(e.value));
  await page.screenshot({ path: join(out, 'viewer-progress.png') });
} catch (err) {
  problems.push(`${err.message}`);
} finally {
  await browser.close();
}
summary.problems = problems;
console.log(JSON.stringify(summary));
process.exit(problems.length ? 1 : 0);
