// Drives the web demo's live-camera mode in headless Chromium with a fake camera fed from a .y4m file.
//
// Usage: node webcam.mjs URL FILE.y4m OUT_DIR [MIN_FRAMES]
// Prints one JSON object on the last line of standard output: what the page showed while streaming and after
// "Finish and export", and the downloaded PLY file's path. Screenshots go to OUT_DIR/live.png and OUT_DIR/done.png.
import chromium from "@sparticuz/chromium";
import puppeteer from "puppeteer-core";
import fs from "node:fs";
import path from "node:path";

const [url, y4m, outDir, minFramesText] = process.argv.slice(2);
const minFrames = Number(minFramesText || 3);
const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
const text = (page, selector) => page.$eval(selector, (element) => element.textContent.trim());
// Gradio prefixes a component's text with its progress overlay ("processing | 0.2/0.2s") while an event that
// outputs to it runs (e.g. a timer tick queued before Finish, which leaves the value as it is).
const PENDING = /processing \|/;

let page;
async function waitFor(what, check, seconds) {
  for (let waited = 0; waited < seconds * 4; waited++) {
    const value = await check();
    if (value) return value;
    await sleep(250);
  }
  const status = page ? await text(page, "#status").catch(() => "?") : "?";
  const readout = page ? await text(page, "#live-readout").catch(() => "?") : "?";
  throw new Error(`timed out after ${seconds} s waiting for ${what} (status: ${status}; readout: ${readout})`);
}

const browser = await puppeteer.launch({
  executablePath: await chromium.executablePath(),
  headless: "shell",
  args: [
    "--no-sandbox",
    "--use-fake-device-for-media-stream", // a fake camera...
    `--use-file-for-fake-video-capture=${y4m}`, // ...playing the rendered frames
    "--use-fake-ui-for-media-stream", // and no permission prompt
    "--use-gl=angle",
    "--use-angle=swiftshader", // WebGL for the 3D view, in software
    "--enable-unsafe-swiftshader",
  ],
});
const result = {};
try {
  page = await browser.newPage();
  await page.setViewport({ width: 1400, height: 1000 });
  await page.goto(url, { waitUntil: "load", timeout: 120000 });
  await page.waitForSelector("#live-tab-button, button[role=tab]", { timeout: 120000 });
  await page.evaluate(() =>
    [...document.querySelectorAll("button[role=tab]")].find((tab) => tab.textContent.includes("Live camera")).click(),
  );
  await page.waitForSelector("#live-start", { visible: true });
  await page.click("#live-start");
  await waitFor("the run to start", async () => (await text(page, "#live-readout")).includes("waiting"), 60);
  await page.click('#live-camera div[title="grant webcam access"] button');
  const record = '#live-camera button[aria-label="capture photo"]';
  await page.waitForSelector(record, { visible: true, timeout: 60000 });
  // Press Record once the camera shows a picture, as a person would: on a loaded machine the button is there before
  // the camera stream plays, and a press then is lost (the page stays at 0 camera frames).
  await waitFor(
    "the camera picture",
    () => page.evaluate(() => {
      const video = document.querySelector("#live-camera video");
      return Boolean(video && video.readyState >= 2 && video.videoWidth > 0);
    }),
    60,
  );
  await page.click(record); // starts streaming the camera to the server
  await waitFor("the recording to start", async () => (await text(page, "#live-camera")).includes("Stop"), 30);
  const live = await waitFor(
    `${minFrames} reconstructed frames`,
    async () => {
      const readout = await text(page, "#live-readout");
      const match = /(\d+) camera frames.*· (\d+) reconstructed.*· (\d+) dropped/.exec(readout);
      return match && Number(match[2]) >= minFrames ? readout : null;
    },
    180,
  );
  result.live_readout = live;
  // The panels follow the run once a second: wait until the status line and the cache panel caught up too.
  const cacheSummary = () =>
    page.evaluate(() => {
      const block = [...document.querySelectorAll(".prose, .md")].find((el) => el.textContent.includes("Cache after frame"));
      return block ? block.textContent.trim() : "";
    });
  await waitFor(
    `the panels at frame ${minFrames}`,
    async () => {
      const status = /Frame (\d+)/.exec(await text(page, "#status"));
      const cache = /Cache after frame (\d+)/.exec(await cacheSummary());
      return status && cache && Number(status[1]) >= minFrames && Number(cache[1]) >= minFrames;
    },
    120,
  );
  result.live_status = await text(page, "#status");
  result.cache_summary = await cacheSummary();
  await page.screenshot({ path: path.join(outDir, "live.png") });

  // Finish and export: pressed once, as a person would (a queued refresh of the panels must not hide the result).
  await page.click("#live-finish");
  result.final_status = await waitFor(
    "the exports",
    async () => {
      const status = await text(page, "#status");
      return status.includes("Done:") && !PENDING.test(status) ? status : null;
    },
    90,
  );
  // Still there a moment later: no refresh queued before the finish overwrote it (read once no event is pending).
  await sleep(2500);
  result.status_after_wait = await waitFor(
    "the status line without a pending event",
    async () => {
      const status = await text(page, "#status");
      return PENDING.test(status) ? null : status;
    },
    30,
  );
  result.final_readout = await text(page, "#live-readout");
  // The download buttons are shown by an update of their own, which can come after the status line's.
  const visibleButtons = () =>
    page.$$eval("button", (buttons) =>
      buttons.filter((button) => button.offsetParent !== null).map((button) => button.textContent.trim()),
    );
  result.downloads = await waitFor(
    "the download buttons",
    async () => {
      const labels = await visibleButtons();
      return labels.includes("Point cloud (PLY)") ? labels : null;
    },
    45,
  );
  // Download the point cloud through the page's button, into OUT_DIR.
  const cdp = await page.createCDPSession();
  await cdp.send("Browser.setDownloadBehavior", { behavior: "allow", downloadPath: outDir });
  await page.evaluate(() =>
    [...document.querySelectorAll("button")]
      .find((button) => button.offsetParent !== null && button.textContent.includes("Point cloud (PLY)"))
      .click(),
  );
  result.ply = await waitFor(
    "the PLY download",
    async () => {
      const names = fs.readdirSync(outDir).filter((name) => name.endsWith(".ply"));
      return names.length ? path.join(outDir, names[0]) : null;
    },
    60,
  );
  await page.screenshot({ path: path.join(outDir, "done.png") });
} catch (error) {
  result.error = String(error && error.stack ? error.stack : error);
  if (page) await page.screenshot({ path: path.join(outDir, "error.png") }).catch(() => {});
} finally {
  await browser.close();
}
console.log(JSON.stringify(result));
