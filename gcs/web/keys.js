// Keyboard flying, mode-2 sticks as QGroundControl operators expect: WASD is the right stick
// (W/S pitch forward/back, A/D roll left/right), the arrows the left stick (↑/↓ climb/descend,
// ←/→ yaw left/right). T take off, L land, H hover, space EMERGENCY.
//
// Signs are the API's FLU ones: roll > 0 right, pitch > 0 forward, gaz > 0 up, yaw > 0 LEFT.
// A move lasts at most 1 s at the station, so while a key is held the move is re-sent every
// 200 ms; releasing the last key sends hover.

export const STICKS = {
  w: ["pitch", +1],
  s: ["pitch", -1],
  a: ["roll", -1],
  d: ["roll", +1],
  arrowup: ["gaz", +1],
  arrowdown: ["gaz", -1],
  arrowleft: ["yaw", +1],
  arrowright: ["yaw", -1],
};
const ACTIONS = { t: "takeoff", l: "land", h: "hover", " ": "emergency" };
const REPEAT_MS = 200;

/** Stick fractions for the held keys, each axis in [-gain, gain]. */
export function sticksOf(held, gain) {
  const sticks = { roll: 0, pitch: 0, gaz: 0, yaw: 0 };
  for (const key of held) {
    const [axis, sign] = STICKS[key];
    sticks[axis] += sign;
  }
  for (const axis of Object.keys(sticks)) sticks[axis] = Math.max(-1, Math.min(1, sticks[axis])) * gain;
  return sticks;
}

export class Keyboard {
  /**
   * @param {{move: (sticks) => void, action: (name: string) => void, gain: () => number,
   *          show: (key: string, down: boolean) => void}} hooks
   *   move: fly with these sticks; action: takeoff | land | hover | emergency;
   *   gain: the stick fraction a key gives; show: light the key on screen.
   */
  constructor(hooks) {
    this.hooks = hooks;
    this.held = new Set();
    this.timer = null;
    // capture, so a focused button or checkbox never sees space/arrows (space would click it)
    window.addEventListener("keydown", (e) => this._down(e), true);
    window.addEventListener("keyup", (e) => this._up(e), true);
    window.addEventListener("blur", () => this.releaseAll());
    document.addEventListener("visibilitychange", () => { if (document.hidden) this.releaseAll(); });
  }

  /** Forget the held keys (focus lost); hover if anything was held. */
  releaseAll() {
    const flying = this.held.size > 0;
    this._forget();
    if (flying) this.hooks.action("hover");
  }

  _forget() {
    for (const key of this.held) this.hooks.show(key, false);
    this.held.clear();
    this._stopRepeat();
  }

  _key(e) {
    if (e.ctrlKey || e.metaKey || e.altKey) return null;
    const key = e.key.toLowerCase();
    return key in STICKS || key in ACTIONS ? key : null;
  }

  _down(e) {
    const key = this._key(e);
    if (key === null) return;
    e.preventDefault();
    e.stopPropagation();
    if (e.repeat) return;
    this.hooks.show(key, true);
    if (key in ACTIONS) {
      if (ACTIONS[key] === "emergency") this._forget();
      this.hooks.action(ACTIONS[key]);
      return;
    }
    this.held.add(key);
    this._send();
    if (this.timer === null) this.timer = setInterval(() => this._send(), REPEAT_MS);
  }

  _up(e) {
    const key = this._key(e);
    if (key === null) return;
    e.preventDefault();
    e.stopPropagation();
    this.hooks.show(key, false);
    if (!this.held.delete(key)) return;
    if (this.held.size === 0) {
      this._stopRepeat();
      this.hooks.action("hover");
    } else {
      this._send();
    }
  }

  _send() {
    this.hooks.move(sticksOf(this.held, this.hooks.gain()));
  }

  _stopRepeat() {
    if (this.timer !== null) clearInterval(this.timer);
    this.timer = null;
  }
}
