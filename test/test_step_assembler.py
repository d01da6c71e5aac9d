"""The recorder's step assembler (pure logic: runs without rclpy)."""
from virtual_cavity.lockstep.step_assembler import StepAssembler


def test_step_assembler_orders_deduplicates_and_knows_complete_steps():
    ts = 10
    asm = StepAssembler(['a', 'b', 'p', 'c'], [1, 1, 2, 5], ts)
    assert asm.complete_steps == 0
    for j, k in ((1, 0), (0, 0), (3, 0), (2, 0), (0, 1), (0, 1), (1, 1)):
        asm.offer(j, k * ts, f'{j}:{k}'.encode())
    assert asm.repeated == [1, 0, 0, 0]
    assert asm.update() == 2          # p covers steps 0-1, c steps 0-4, a and b up to 1
    idx, data, times = asm.pop_ready()
    assert data == [b'0:0', b'1:0', b'2:0', b'3:0', b'0:1', b'1:1'] and times == [0, 0, 0, 0,
                                                                                10, 10]
    asm.offer(0, 2 * ts, b'0:2')
    asm.offer(1, 2 * ts, b'1:2')
    assert asm.update() == 2           # step 2 needs p at 2
    asm.offer(2, 2 * ts, b'2:2')
    assert asm.update() == 3
    asm.offer(0, 25, b'off-grid')
    idx, data, times = asm.pop_ready(everything=True)
    assert data == [b'0:2', b'1:2', b'2:2', b'off-grid'] and times == [20, 20, 20, 25]


def test_step_assembler_keeps_stray_messages_and_drops_only_repeats():
    ts = 10
    asm = StepAssembler(['probe', 'drive'], [1, 1], ts)
    for k in range(3):
        asm.offer(0, k * ts, b'p%d' % k)
    assert asm.offer(1, 0, b'd0')
    assert not asm.offer(1, 0, b'd0')          # a repeat (re-published sample): dropped
    assert asm.offer(1, 4 * ts, b'future')     # a stray future stamp: kept
    assert asm.offer(1, 1 * ts, b'd1')         # ... and the real answers after it are too
    assert asm.offer(1, 0, b'stale')           # a stale stamp with other bytes: kept
    assert asm.offer(1, 2 * ts, b'd2')
    # a master that ran ahead publishes an earlier sample again: still a repeat
    assert not asm.offer(0, 1 * ts, b'p1') and asm.offer(0, 1 * ts, b'p1 other bytes')
    assert asm.repeated == [1, 1] and asm.out_of_order == [1, 3]
    assert asm.update() == 3
    _, data, times = asm.pop_ready()
    assert data == [b'p0', b'd0', b'stale', b'p1', b'p1 other bytes', b'd1', b'p2', b'd2']
    assert times == [0, 0, 0, 10, 10, 10, 20, 20]
    assert asm.pop_ready(everything=True)[1:] == ([b'future'], [40])
