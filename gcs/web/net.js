// Talking to the station: REST with the token, WebSockets that reconnect with backoff, and a
// command line that keeps commands in order (a key-up's hover must not overtake the last move).

// A station bound to the network is opened as /?token=T: fetches send it as a Bearer header,
// WebSockets (which cannot carry headers) in the query.
const TOKEN = new URLSearchParams(location.search).get("token");

const BACKOFF_FIRST_MS = 250;
const BACKOFF_MAX_MS = 5000;

/**
 * One REST call. Never throws: resolves to {ok, status, data, error}, where error is a short
 * text for the operator (the 409 reason, the 422 field, or the network failure).
 */
export async function api(method, path, body) {
  const headers = {};
  if (TOKEN) headers.Authorization = `Bearer ${TOKEN}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let response;
  try {
    response = await fetch(path, {
      method, headers, body: body === undefined ? undefined : JSON.stringify(body), cache: "no-store",
    });
  } catch (err) {
    return { ok: false, status: 0, data: null, error: `station unreachable (${err.message})` };
  }
  let data = null;
  try {
    data = await response.json();
  } catch {
    // an empty or non-JSON body: the status says enough
  }
  return { ok: response.ok, status: response.status, data, error: response.ok ? null : describe(response, data) };
}

/** The operator's one-line reading of an error response. */
function describe(response, data) {
  const detail = data?.detail;
  if (Array.isArray(detail)) {  // FastAPI's 422: [{loc: [...], msg}, ...]
    return detail.map((d) => `${(d.loc ?? []).filter((p) => p !== "body").join(".")}: ${d.msg}`).join("; ");
  }
  if (typeof detail === "string") return detail;
  return `HTTP ${response.status} ${response.statusText}`;
}

export function wsUrl(path) {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const query = TOKEN ? `?token=${encodeURIComponent(TOKEN)}` : "";
  return `${scheme}://${location.host}${path}${query}`;
}

/** A WebSocket that comes back after a close, waiting 250 ms, 500 ms, ... up to 5 s. */
export class ReconnectingSocket {
  /**
   * @param {string} path e.g. "/ws/telemetry"
   * @param {{onOpen?: () => void, onMessage: (MessageEvent) => void, onClose?: () => void}} handlers
   */
  constructor(path, { onOpen = () => {}, onMessage, onClose = () => {} }) {
    this.path = path;
    this.handlers = { onOpen, onMessage, onClose };
    this.delayMs = BACKOFF_FIRST_MS;
    this.ws = null;
    this._connect();
  }

  get open() {
    return this.ws !== null && this.ws.readyState === WebSocket.OPEN;
  }

  send(text) {
    if (this.open) this.ws.send(text);
  }

  _connect() {
    const ws = new WebSocket(wsUrl(this.path));
    ws.binaryType = "blob";
    this.ws = ws;
    ws.onopen = () => {
      this.delayMs = BACKOFF_FIRST_MS;
      this.handlers.onOpen();
    };
    ws.onmessage = (event) => this.handlers.onMessage(event);
    ws.onclose = () => {
      this.handlers.onClose();
      setTimeout(() => this._connect(), this.delayMs);
      this.delayMs = Math.min(this.delayMs * 2, BACKOFF_MAX_MS);
    };
  }
}

const MOVE_PATH = "/api/commands/move";

/**
 * Commands one at a time, in order. A move replaces a move still waiting at the end of the
 * queue (only the newest stick position matters); everything else waits its turn. Emergency does
 * not come through here: it must never queue behind anything.
 */
export class CommandLine {
  /** @param {(result: object, path: string) => void} onResult called after every command */
  constructor(onResult) {
    this.onResult = onResult;
    this.queue = [];
    this.busy = false;
  }

  send(path, body) {
    const last = this.queue[this.queue.length - 1];
    if (path === MOVE_PATH && last?.path === MOVE_PATH) last.body = body;
    else this.queue.push({ path, body });
    this._run();
  }

  clear() {
    this.queue.length = 0;
  }

  async _run() {
    if (this.busy) return;
    this.busy = true;
    while (this.queue.length) {
      const { path, body } = this.queue.shift();
      this.onResult(await api("POST", path, body), path);
    }
    this.busy = false;
  }
}
