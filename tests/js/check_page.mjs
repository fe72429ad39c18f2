// node check_page.mjs PAGE.html SCREENSHOT.png [CHROMIUM]
// Opens a report page in headless Chromium, waits for its <model-viewer> to load the model and
// prints JSON: whether it loaded, the share of the viewer's pixels that differ from its
// background, and every console error and page error.
import { chromium } from "playwright-core";
import { pathToFileURL } from "node:url";

const [page_path, screenshot, executable = "/usr/bin/chromium"] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: executable,
  headless: true,
  args: ["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"],
});
const errors = [];
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 900 } });
  page.on("console", (message) => { if (message.type() === "error") errors.push(message.text()); });
  page.on("pageerror", (error) => errors.push(String(error)));
  await page.goto(pathToFileURL(page_path).href, { waitUntil: "load", timeout: 120000 });
  const loaded = await page.waitForFunction(() => {
    const viewer = document.querySelector("model-viewer");
    return viewer !== null && viewer.loaded === true;
  }, null, { timeout: 120000 }).then(() => true, () => false);
  const drawn = loaded ? await page.evaluate(async () => {
    const viewer = document.querySelector("model-viewer");
    await new Promise((done) => requestAnimationFrame(() => requestAnimationFrame(done)));
    const bitmap = await createImageBitmap(await viewer.toBlob({ idealAspect: false }));
    const canvas = new OffscreenCanvas(bitmap.width, bitmap.height);
    const context = canvas.getContext("2d");
    context.drawImage(bitmap, 0, 0);
    const { data } = context.getImageData(0, 0, bitmap.width, bitmap.height);
    // the first pixel is the background's colour (the model is framed in the middle)
    let differ = 0;
    for (let i = 0; i < data.length; i += 4) {
      const d = Math.abs(data[i] - data[0]) + Math.abs(data[i + 1] - data[1]) + Math.abs(data[i + 2] - data[2]);
      if (d > 24) differ += 1;
    }
    return { width: bitmap.width, height: bitmap.height, share: differ / (data.length / 4) };
  }) : null;
  await page.screenshot({ path: screenshot, fullPage: false });
  console.log(JSON.stringify({ loaded, drawn, errors }));
} finally {
  await browser.close();
}
