// Drives one page of a running Chromium through the DevTools protocol, with Node's own WebSocket:
//
//   node --experimental-websocket banet_tf/web/tools/cdp.mjs BROWSER_WS_URL PAGE_URL TIMEOUT_S < expressions.json
//
// Opens PAGE_URL in a new tab, waits for `window.banet.ready`, then evaluates each expression of the JSON
// list on stdin in turn (awaiting promises) and prints one JSON object on stdout:
// `{results: [...], exceptions: [...], console: [...]}`, the page's uncaught exceptions and its console
// errors and warnings included, so that the caller sees what a user's console would show. Exits 1 with a
// message on stderr when the page does not answer within TIMEOUT_S. With CDP_SCREENSHOT=FILE.png set, the
// page as it then looks is written there (1280x1000).

import {readFileSync, writeFileSync} from 'node:fs';

const [browserUrl, pageUrl, timeoutText] = process.argv.slice(2);
if (!browserUrl || !pageUrl) {
  console.error('usage: node --experimental-websocket cdp.mjs BROWSER_WS_URL PAGE_URL [TIMEOUT_S] < expressions.json');
  process.exit(2);
}
const timeoutMs = 1000 * Number(timeoutText || 120);
const expressions = JSON.parse(readFileSync(0, 'utf8'));
let doing = 'opening the page';
const timer = setTimeout(() => {
  console.error(`cdp: the page did not finish within ${timeoutMs / 1000} s, ${doing}`);
  process.exit(1);
}, timeoutMs);

const socket = new WebSocket(browserUrl);
const pending = new Map();
const listeners = [];
let nextId = 1;

socket.addEventListener('message', (event) => {
  const message = JSON.parse(event.data);
  if (message.id !== undefined && pending.has(message.id)) {
    const {resolve, reject} = pending.get(message.id);
    pending.delete(message.id);
    if (message.error) reject(new Error(`${message.error.message} (${message.error.code})`));
    else resolve(message.result);
  } else if (message.method) {
    for (const listener of listeners) listener(message);
  }
});

function send(method, params = {}, sessionId = undefined) {
  const id = nextId++;
  socket.send(JSON.stringify({id, method, params, ...(sessionId ? {sessionId} : {})}));
  return new Promise((resolve, reject) => pending.set(id, {resolve, reject}));
}

await new Promise((resolve, reject) => {
  socket.addEventListener('open', resolve, {once: true});
  socket.addEventListener('error', () => reject(new Error(`cannot connect to ${browserUrl}`)), {once: true});
});

const exceptions = [], consoleLines = [];
const {targetId} = await send('Target.createTarget', {url: 'about:blank'});
const {sessionId} = await send('Target.attachToTarget', {targetId, flatten: true});
listeners.push((message) => {
  if (message.sessionId !== sessionId) return;
  if (message.method === 'Runtime.exceptionThrown') {
    const details = message.params.exceptionDetails;
    exceptions.push(details.exception?.description ?? details.text);
  } else if (message.method === 'Runtime.consoleAPICalled' && ['error', 'warning'].includes(message.params.type)) {
    consoleLines.push(`${message.params.type}: ` + message.params.args.map((a) => a.value ?? a.description ?? '')
      .join(' '));
  } else if (message.method === 'Log.entryAdded' && ['error', 'warning'].includes(message.params.entry.level)) {
    consoleLines.push(`${message.params.entry.level}: ${message.params.entry.text} ${message.params.entry.url ?? ''}`);
  }
});
await send('Runtime.enable', {}, sessionId);
await send('Log.enable', {}, sessionId);
await send('Page.enable', {}, sessionId);
if (process.env.CDP_SCREENSHOT) {
  await send('Emulation.setDeviceMetricsOverride', {width: 1280, height: 1000, deviceScaleFactor: 1, mobile: false},
    sessionId);
}
await send('Page.navigate', {url: pageUrl}, sessionId);

async function evaluate(expression) {
  const {result, exceptionDetails} = await send('Runtime.evaluate',
    {expression, awaitPromise: true, returnByValue: true}, sessionId);
  if (exceptionDetails) throw new Error(exceptionDetails.exception?.description ?? exceptionDetails.text);
  return result.value;
}

// The page defines window.banet once its module has run; its start-up may then take a while.
for (;;) {
  const found = await evaluate('typeof window.banet === "object"').catch(() => false);
  if (found) break;
  await new Promise((resolve) => setTimeout(resolve, 100));
}
doing = 'waiting for window.banet.ready';
await evaluate('window.banet.ready');
const results = [];
for (const [i, expression] of expressions.entries()) {
  doing = `evaluating expression ${i + 1} of ${expressions.length}: ${expression.slice(0, 160)}`;
  results.push(await evaluate(expression));
}
if (process.env.CDP_SCREENSHOT) {
  const {data} = await send('Page.captureScreenshot', {format: 'png'}, sessionId);
  writeFileSync(process.env.CDP_SCREENSHOT, Buffer.from(data, 'base64'));
}
await send('Target.closeTarget', {targetId});
clearTimeout(timer);
socket.close();
// Exit only once the pipe has taken the whole answer: an exit right after write() cuts a large one short.
process.stdout.write(JSON.stringify({results, exceptions, console: consoleLines}) + '\n', () => process.exit(0));
