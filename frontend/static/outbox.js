/* The labelling page's outbox: labels and undos on their way to the server, and the labels
 * given on this page that can still be undone.
 *
 * Labels are never lost: each carries a client-made id and stays in the outbox, kept in
 * localStorage, until the server has answered it; it is re-sent with the same id after
 * network errors and 5xx (the server stores a replayed id once), also on the next visit, and
 * with keepalive so closing the tab does not cancel it. Undo is `DELETE labels/{id}`, safe to
 * repeat, so it is queued and retried the same way; `DELETE labels/last` (used when the page
 * has no history, e.g. storage was cleared) is not safe to repeat and is sent once. The outbox
 * is sent in order, one request at a time; what each answer means is the page's business.
 */

import { ApiError, readError, retryable, send, untilAnswered } from "./retry.js";

const HISTORY_SIZE = 50;

/** A label id matching ^[A-Za-z0-9_-]{8,64}$. randomUUID needs a secure context; plain
 * http on a LAN address is not one, so fall back to getRandomValues there. */
export function newLabelId() {
  if (typeof crypto.randomUUID === "function") return crypto.randomUUID().replace(/-/g, "");
  const bytes = crypto.getRandomValues(new Uint8Array(16));
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

/** One value kept in localStorage as JSON; storage may be disabled or full. */
export class Stored {
  constructor(key, fallback) {
    this.key = key;
    this.fallback = fallback;
  }
  load() {
    try {
      const raw = localStorage.getItem(this.key);
      return raw ? JSON.parse(raw) : this.fallback;
    } catch {
      return this.fallback;
    }
  }
  save(value) {
    try {
      localStorage.setItem(this.key, JSON.stringify(value));
    } catch {
      // the copy in memory still holds it
    }
  }
  clear() {
    try {
      localStorage.removeItem(this.key);
    } catch {
      // as above
    }
  }
}

const LABEL_MESSAGES = {
  network: "Connection problem — your answer is kept and will be sent again…",
  busy: "The server is busy — your answer is kept and will be sent again…",
};
const UNDO_MESSAGES = {
  network: "Connection problem — your undo will be sent again…",
  busy: "The server is busy — your undo will be sent again…",
};

export class Outbox {
  /** `onRetry(message)` is told while a request waits to be sent again, `onAnswer()` once the
   * server answered. */
  constructor(api, stageIndex, { onRetry, onAnswer }) {
    this.api = api;
    const suffix = `${api}:${stageIndex}`;
    this.store = new Stored(`rbrl:outbox:${suffix}`, []);
    this.historyStore = new Stored(`rbrl:labels:${suffix}`, []);
    this.items = []; // {type: "label", body, name} | {type: "undo", id} | {type: "undo-last"}
    this.history = []; // labels given and not undone, oldest first: {id, query}
    this.onRetry = onRetry;
    this.onAnswer = onAnswer;
  }

  get length() {
    return this.items.length;
  }

  /** What an earlier visit of this stage left unsent or undoable. */
  load() {
    this.items = this.store.load().filter((item) => item && (item.type === "label" || item.type === "undo"));
    this.history = this.historyStore.load().filter((item) => item && item.id && item.query);
    this.adoptOldOutbox();
    this.forgetOtherStages();
  }

  /** A label left by the page's earlier version, which kept one under another key. */
  adoptOldOutbox() {
    const old = new Stored(`rbrl:pending-label:${this.api}`, null);
    const body = old.load();
    if (body && body.id && body.query_id !== undefined && !this.items.some((i) => i.body && i.body.id === body.id)) {
      this.items.unshift({ type: "label", body, name: null });
      this.save();
    }
    old.clear();
  }

  /** Outboxes and histories of this participant's other stages can never be sent or undone now. */
  forgetOtherStages() {
    try {
      const mine = new Set([this.store.key, this.historyStore.key]);
      const prefixes = [`rbrl:outbox:${this.api}:`, `rbrl:labels:${this.api}:`];
      for (let i = localStorage.length - 1; i >= 0; i--) {
        const key = localStorage.key(i);
        if (key && !mine.has(key) && prefixes.some((p) => key.startsWith(p))) localStorage.removeItem(key);
      }
    } catch {
      // storage disabled
    }
  }

  push(item) {
    this.items.push(item);
    this.save();
  }

  save() {
    // "undo-last" is not safe to repeat after a reload: it stays in memory only.
    const lasting = this.items.filter((item) => item.type !== "undo-last");
    if (lasting.length) this.store.save(lasting);
    else this.store.clear();
  }

  // --- the labels that can be undone ---------------------------------------------------------

  remember(id, query) {
    this.history.push({ id, query });
    if (this.history.length > HISTORY_SIZE) this.history.splice(0, this.history.length - HISTORY_SIZE);
    this.historyStore.save(this.history);
  }

  /** The last label given and not undone ({id, query}), taken off the history; or undefined. */
  takeLast() {
    const last = this.history.pop();
    this.historyStore.save(this.history);
    return last;
  }

  /** Forget a label the server refused: it cannot be undone. */
  forget(id) {
    const i = this.history.findIndex((h) => h.id === id);
    if (i >= 0) {
      this.history.splice(i, 1);
      this.historyStore.save(this.history);
    }
  }

  // --- sending -------------------------------------------------------------------------------

  /**
   * Send the first item until the server has answered it, then drop it. Resolves with
   * {item, answer} (the server's JSON), {item, refused: ApiError}, or, for an "undo-last" the
   * network lost, {item, offline: true}. Anything else unexpected throws, and the item stays.
   */
  async sendFirst() {
    const item = this.items[0];
    let outcome;
    try {
      const answer =
        item.type === "label"
          ? await this.request("POST", "/labels", item.body, LABEL_MESSAGES)
          : await this.request("DELETE", item.type === "undo" ? `/labels/${encodeURIComponent(item.id)}` : "/labels/last",
              undefined, { ...UNDO_MESSAGES, once: item.type !== "undo" });
      outcome = { item, answer };
    } catch (err) {
      if (err instanceof ApiError) outcome = { item, refused: err };
      else if (item.type === "undo-last") outcome = { item, offline: true };
      else throw err;
    }
    // Dropped only once answered: if anything else goes wrong it stays, also in storage.
    if (this.items[0] === item) this.items.shift();
    this.save();
    return outcome;
  }

  /**
   * One request until the server answers it: network errors and 5xx are retried with the same
   * body (unless `once`); a 2xx resolves with its JSON body, any other status throws ApiError.
   */
  async request(method, path, body, { network, busy, once = false }) {
    const response = await untilAnswered(() => send(this.api + path, method, body, { keepalive: true }), {
      retryNetwork: !once,
      retryStatus: (status) => retryable(status) && !(once && status >= 500),
      onRetry: (busyAnswer) => this.onRetry(busyAnswer ? busy : network),
    });
    if (response.ok) {
      this.onAnswer();
      return response.json().catch(() => null);
    }
    throw await readError(response);
  }
}
