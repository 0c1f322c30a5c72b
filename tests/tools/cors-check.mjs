// From pages on two other origins in the same headless Chromium, calls the API at BASE with
// KEY: http://localhost:PORT (which the server lists in AUTORECON_CORS_ORIGINS) and
// http://127.0.0.1:PORT (which it does not). Both pages are served here, on PORT.
//
//   node cors-check.mjs BASE KEY PORT
//
// Prints {"allowed": {...}, "other": {...}} on stdout: what each page's fetch gave.
import http from 'node:http';
import { existsSync } from 'node:fs';
import puppeteer from 'puppeteer-core';

const [base, key, port] = process.argv.slice(2);
const executablePath = process.env.CHROMIUM
  || ['/usr/bin/chromium', '/usr/bin/chromium-browser'].find(existsSync);
if (!executablePath) {
  console.error('chromium not found: run scripts/setup.sh (Debian package chromium) or set CHROMIUM');
  process.exit(1);
}
const pages = http.createServer((_, res) => {
  res.writeHead(200, { 'content-type': 'text/html' });
  res.end('<!doctype html><title>a tool</title>');
});
await new Promise((resolve) => pages.listen(Number(port), '127.0.0.1', resolve));
const browser = await puppeteer.launch({ executablePath, headless: true, args: ['--no-sandbox'] });
const result = {};
try {
  for (const [name, origin] of [['allowed', `http://localhost:${port}`], ['other', `http://127.0.0.1:${port}`]]) {
    const page = await browser.newPage();
    await page.goto(`${origin}/`);
    result[name] = await page.evaluate(async (base, key) => {
      try {
        const response = await fetch(`${base}/v1/jobs`, { headers: { Authorization: `Bearer ${key}` } });
        const body = await response.json();
        return { origin: location.origin, status: response.status, jobs: Array.isArray(body.jobs), request_id: response.headers.get('x-request-id') };
      } catch (err) {
        return { origin: location.origin, error: String(err) };
      }
    }, base, key);
    await page.close();
  }
} finally {
  await browser.close();
  pages.close();
}
console.log(JSON.stringify(result));
