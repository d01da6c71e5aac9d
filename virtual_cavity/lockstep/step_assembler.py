"""The recorder's step assembler: the messages of a run released step by step, in the
canonical order of one step (pure logic, no ROS: ``virtual_cavity.ros.recorder_node`` feeds it
from its raw subscriptions and writes what it releases into the bag)."""
from __future__ import annotations

import collections
from collections.abc import Sequence


class StepAssembler:
    """Collects the messages of a run and releases them step by step, in canonical order.

    ``topics``: the recorded topics in the order of one step; ``periods[j]``: topic j has a
    message at the steps k with ``k % periods[j] == 0``.  :meth:`offer` takes one message (its
    stamp in ns) and drops a repeat (the same bytes with the stamp of the topic's last message,
or of one of its messages not released yet);
    a message stamped before the last one is kept, in stamp order; :attr:`complete_ns`
    is the time bound below which every expected message has arrived; :meth:`pop_ready`
    returns the messages of the complete steps, step by step in topic order.  No ROS here.
    """

    def __init__(self, topics: Sequence[str], periods: Sequence[int], ts_ns: int):
        if len(topics) != len(periods):
            raise ValueError('one period per topic')
        if ts_ns <= 0:
            raise ValueError('ts_ns must be > 0')
        self.topics = list(topics)
        self.ts_ns = int(ts_ns)
        self.span = [int(p) * self.ts_ns for p in periods]   # ns covered by one message
        n = len(self.topics)
        self.last = [-1] * n                                 # last stamp per topic
        self.covered = [0] * n                               # last + span, per topic
        self.pending = [collections.deque() for _ in range(n)]
        self.counts = [0] * n                                # accepted messages per topic
        self.repeated = [0] * n                              # dropped (repeats)
        self.last_data: list[bytes] = [b''] * n              # bytes of the last message
        self.out_of_order = [0] * n                          # kept, stamped before the last
        self.complete_ns = 0
        self.emitted_ns = 0                                  # pop_ready released below this
        self.last_probe_ns: int | None = None

    @property
    def complete_steps(self) -> int:
        """Steps 0 .. n-1 are complete: n (= complete_ns / Ts)."""
        return -(-self.complete_ns // self.ts_ns)

    def offer(self, j: int, t: int, data: bytes) -> bool:
        """Take message ``data`` of topic j stamped t [ns]; False if dropped (a repeat)."""
        if t <= self.last[j]:
            if (t == self.last[j] and data == self.last_data[j]) or self._pending(j, t, data):
                self.repeated[j] += 1
                return False
            # a stray message (a faulty publisher's stamp): kept, in stamp order
            self.out_of_order[j] += t < self.last[j]
            self.counts[j] += 1
            q = self.pending[j]
            i = len(q)
            while i and q[i - 1][0] > t:
                i -= 1
            q.insert(i, (t, data))
            return True
        self.last[j] = t
        self.last_data[j] = data
        self.counts[j] += 1
        self.pending[j].append((t, data))
        c = t + self.span[j]
        if c > self.covered[j]:
            self.covered[j] = c
        return True

    def _pending(self, j: int, t: int, data: bytes) -> bool:
        """A message of topic j with stamp t and these bytes waits to be released (a sample
        published again by a master that ran ahead of its answers)."""
        q = self.pending[j]
        for i in range(len(q) - 1, -1, -1):
            ti, di = q[i]
            if ti < t:
                return False
            if ti == t and di == data:
                return True
        return False

    def update(self) -> int:
        """Recompute :attr:`complete_ns` after offers; returns :attr:`complete_steps`."""
        c = min(self.covered) if self.covered else 0
        if c > self.complete_ns:
            self.complete_ns = c
        return self.complete_steps

    def pop_ready(self, everything: bool = False) -> tuple[list[int], list[bytes], list[int]]:
        """(topic indices, payloads, log times) of the complete steps not released yet.

        Step by step, topics in order within a step.  A message whose stamp is off the step
        grid (or that arrived after its step was released) comes out too, after them.
        ``everything``: release all pending messages (end of the recording), sorted by
        (stamp, topic order).
        """
        idx: list[int] = []
        out: list[bytes] = []
        times: list[int] = []
        pend = self.pending
        if everything:
            items = sorted(((t, j, d) for j, q in enumerate(pend) for t, d in q),
                           key=lambda x: (x[0], x[1]))
            for q in pend:
                q.clear()
            for t, j, d in items:
                idx.append(j)
                out.append(d)
                times.append(t)
            self.emitted_ns = max(self.emitted_ns, self.complete_ns,
                                  (items[-1][0] + 1) if items else 0)
            return idx, out, times
        end = self.complete_ns
        if end <= self.emitted_ns:
            return idx, out, times
        ts = self.ts_ns
        t = self.emitted_ns
        nt = len(pend)
        while t < end:
            for j in range(nt):
                q = pend[j]
                while q and q[0][0] == t:
                    d = q.popleft()[1]
                    idx.append(j)
                    out.append(d)
                    times.append(t)
            t += ts
        for j in range(nt):     # off-grid or late messages below the bound
            q = pend[j]
            while q and q[0][0] < end:
                tt, d = q.popleft()
                idx.append(j)
                out.append(d)
                times.append(tt)
        self.emitted_ns = end
        return idx, out, times
