"""The outputs of a run: ``metrics.json``, ``series.npz``, the figures, the tuner loop at the
measured latency of a real-time run, and the printed summary."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim.verdict import UNSTABLE_STATUSES, judge, window_counts
from virtual_cavity.cli.exits import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_UNSTABLE

#: statuses of a run that ran to its end or was stopped by the plant's checks (its metrics,
#: figures and tuner-loop analysis are written)
RAN = ('completed', 'quench') + UNSTABLE_STATUSES


def scheduling_text(os_state: dict) -> str:
    """What a real-time run pinned and asked for, and what Linux refused (``real_time.os``)."""
    parts = [f"loop: SCHED_FIFO {os_state.get('sched_fifo', '?')}", os_state.get('cpu', '?'),
             f"mlockall {os_state.get('mlockall', '?')}",
             f"timer slack {os_state.get('timer_slack', '?')}"]
    for key, name in (('other_threads', "the cavity node's other threads"),
                      ('tuner_node', 'tuner node'), ('bag_writer', 'bag writer')):
        if os_state.get(key):
            parts.append(f'{name}: {os_state[key]}')
    return '; '.join(parts)


def finish(sc, res, out: Path, wall_s: float, open_loop=None, figures: bool = True,
           open_loop_spectrum=None,
           save_series: bool = True, metrics=None, startup_s: float | None = None,
           extra_files: tuple = ('params.yaml',), external: tuple = (),
           cpu_s: float | None = None, accept_degraded: bool = False) -> int:
    """Write series, metrics.json and figures of a run result; print a summary; exit code.

    ``metrics``: precomputed (streamed) metrics; else they are computed from the series.
    ``startup_s``: the start-up before the run (printed, not in metrics.json).  ``wall_s`` NaN:
    not known (a report from a recording).  ``extra_files``: the other files the command wrote
    into ``out`` (named in the list of outputs).  ``cpu_s``: the CPU time of this process
    over the run [core-s], every thread (the in-process engine's run, twin and bag writer).

    The status is judged by the rule of :mod:`virtual_cavity.sim.verdict` (a completed run may
    become ``saturated``, ``limit_cycle`` or, real-time, ``degraded``; ``res`` gets the verdict);
    ``accept_degraded``: a ``degraded`` run exits 0.
    """
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.analysis import metrics as mx

    if save_series:
        res.series.save(out / 'series.npz')
    m = metrics
    if m is None:
        m = mx.compute(res.series, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg,
                       sc.run.settle_s,
                       sc.plant.microphonics.line_hz if sc.plant.microphonics.enabled else 0.0,
                       open_loop=open_loop, forward_w_per_v2=mx.forward_w_per_v2(sc.plant))
    m = mx.with_quench(m, getattr(res, 'quench', None))
    if 'piezo_at_limit_fraction' not in m:
        # (a streamed in-process run counted them as it ran)
        m = {**m, **window_counts(res.series, sc)}
    doc = {
        'scenario': sc.name, 'description': sc.description, 'engine': res.engine,
        'status': res.status, 'reason': res.reason, 'stopped_at_s': res.stopped_at_s,
        'seed': sc.run.seed, 'ts_s': sc.plant.ts_s,
        'wall_time_s': wall_s if math.isfinite(wall_s) else None,
        'cpu_time_s': cpu_s,
        'simulated_s_per_wall_s': m['duration_s'] / wall_s if wall_s > 0 else None,
        'bag': str(out / 'bag') if (out / 'bag').is_dir() else None,
        'piezo_clip_count': res.piezo_clip_count,
        'rejected_answers': (getattr(res, 'lockstep', None) or {}).get('rejected'),
        'series_decimated': bool(getattr(res, 'decimated', False)),
        'real_time': (getattr(res, 'lockstep', None) or {}).get('real_time'),
        'external': list(external),
        'open_loop_reference': ('not comparable: the RF controller is external'
                                if 'llrf' in external else
                                'same scenario and seed, tuner loop open' if open_loop is not None
                                or 'suppression_factor' in m else 'none'),
        'metrics': m,
    }
    # the loop analysis with the measured latency, for a run whose tuner loop ran to its end
    # (not for one stopped by a fault or Ctrl-C: it would only delay the end)
    if doc['real_time'] and doc['real_time'].get('tuner_latency') and res.status in RAN:
        doc['real_time'] = dict(doc['real_time'], tuner_loop=_latency_margins(sc, doc['real_time']))
    res.status, res.reason = judge(res.status, res.reason, m, sc.run, doc['real_time'])
    doc['status'], doc['reason'] = res.status, res.reason
    (out / 'metrics.json').write_text(json.dumps(doc, indent=2, default=_json_default) + '\n')
    if figures and len(res.series) > 1:
        # local: start-up of vcav (the layers of a command load when it runs)
        from virtual_cavity.analysis.figures import run_figures
        run_figures(res.series, sc, out, open_loop, spectrum=res.spectrum,
                    open_loop_spectrum=open_loop_spectrum)
    latency_png = figures and doc['real_time'] and doc['bag'] and _latency_figure(sc, doc, out)
    print(summary(doc, startup_s))
    names = ['metrics.json'] + (['series.npz'] if save_series else []) + list(extra_files) \
        + (['bag/'] if doc['bag'] else []) \
        + (['distributed/'] if res.engine == 'distributed' and (out / 'distributed').is_dir()
           else []) \
        + (['filling.png', 'detuning_time.png', 'detuning_spectrum.png']
           if figures and len(res.series) > 1 else []) \
        + (['tuner_latency.png', 'block_lateness.png'] if latency_png else [])
    print(f'outputs in {out}/ ({", ".join(names)})')
    return exit_code(res.status, accept_degraded)


def exit_code(status: str, accept_degraded: bool = False) -> int:
    """The exit status of a run of ``status``: 0 completed or quench (and degraded with
    ``accept_degraded``), 3 unstable, saturated, limit_cycle, degraded, 130 interrupted, 4
    failed (or anything else)."""
    if status == 'degraded' and accept_degraded:
        return EXIT_OK
    if status in UNSTABLE_STATUSES:
        return EXIT_UNSTABLE
    return {'completed': EXIT_OK, 'quench': EXIT_OK,
            'interrupted': EXIT_INTERRUPTED}.get(status, EXIT_FAILED)


def _latency_margins(sc, rt: dict) -> dict:
    """The linearised tuner loop with the run's measured tuner latency (p50, p99) added to
    the piezo delay (analysis.loop_analysis.latency_margins), at the tuner rate of the run."""
    from virtual_cavity.threads import single_thread_blas  # local: start-up (threadpoolctl)
    from virtual_cavity.analysis.loop_analysis import latency_margins  # local: start-up (scipy)
    lat = rt['tuner_latency']
    sc_rt = dataclasses.replace(sc, tuner=dataclasses.replace(sc.tuner,
                                                              rate_divider=rt['rate_divider']))
    # small matrices: one BLAS thread (two threads on a loaded 2-core machine took 9x longer)
    with single_thread_blas():
        return latency_margins(sc_rt, {q: lat.get(f'{q}_s') for q in ('p50', 'p99')})


def _latency_figure(sc, doc, out: Path) -> bool:
    """tuner_latency.png of a recorded real-time run (the latencies of /cavity/piezo_applied)."""
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.analysis.figures import lateness_histogram, latency_histogram
    from virtual_cavity.storage.columns import read_vector3_columns
    lat = read_vector3_columns(doc['bag'], [T.PIEZO_APPLIED])[T.PIEZO_APPLIED].z.tolist()
    rt = doc['real_time']
    rate = 1.0 / (sc.plant.ts_s * rt['rate_divider'])
    title = (f'scenario {sc.name} ({sc.description}), real-time mode: the tuner node '
             f'at {rate / 1e3:g} kHz over ROS 2' if sc.description else
             f'scenario {sc.name}, real-time mode')
    latency_histogram(lat, out / 'tuner_latency.png', rate, title)
    if rt.get('lateness'):
        lateness_histogram(rt['lateness'], out / 'block_lateness.png',
                           sc.plant.ts_s * rt['block_steps'], title)
    return True


def summary(doc, startup_s: float | None = None) -> str:
    m = doc['metrics']
    lines = [f"scenario {doc['scenario']} ({doc['description']}), {doc['engine']}: "
             f"{doc['status']}" + (f" - {doc['reason']}" if doc['reason'] else '')]

    def g(k, fmt='{:.4g}'):
        v = m.get(k)
        return 'n/a' if v is None or (isinstance(v, float) and not math.isfinite(v)) \
            else fmt.format(v)

    def us(x) -> str:
        return f'{1e6 * x:.0f} us' if x is not None and math.isfinite(x) else 'n/a'
    rt = doc.get('real_time')
    if rt:
        lat = rt['tuner_latency']
        lines.append(f"  real-time mode: real-time factor of the plant x{rt['real_time_factor']:.4f} "
                     f"(simulated / the plant loop's wall time); plant lateness "
                     f"max {1e3 * rt['lateness_max_s']:.2f} ms, {rt['blocks_late_over_1ms']} "
                     f"blocks > 1 ms; tuner latency p50 {us(lat['p50_s'])}, p99 "
                     f"{us(lat['p99_s'])}, max {us(lat['max_s'])}; "
                     f"{rt['answers']['late']} late, {rt['missing']} missing answers"
                     + (' (' + ', '.join(f'{v} {k}' for k, v in rt['missing_by_cause'].items()
                                         if v) + ')' if rt.get('missing_by_cause')
                        and rt['missing'] else ''))
        if rt.get('lateness'):
            la = rt['lateness']
            lines.append(f"  block lateness p50 {us(la['p50_s'])}, p99 {us(la['p99_s'])}, "
                         f"p99.99 {us(la['p9999_s'])}")
        lines.append('  scheduling: ' + scheduling_text(rt.get('os') or {}))
        tl = rt.get('tuner_loop')
        if tl:
            def at(q):
                r = tl.get(q)
                if not r:
                    return f'{q} n/a'
                if r['stable'] is None:
                    return f"{q} ({1e6 * r['latency_s']:.0f} us) {r['note']}"
                if not r['stable']:
                    return f"{q} ({1e6 * r['latency_s']:.0f} us) unstable"
                return (f"{q} ({1e6 * r['latency_s']:.0f} us) phase margin "
                        f"{r['phase_margin_deg']:.1f} deg, gain margin {r['gain_margin_db']:.1f} dB")
            lines.append(f"  tuner loop with the measured latency added to the piezo delay "
                         f"(linearised): {'; '.join(at(q) for q in ('p50', 'p99'))}; "
                         + (f"unstable from a latency of {1e3 * tl['latency_limit_s']:.3g} ms"
                            if math.isfinite(tl['latency_limit_s']) else
                            'no latency limit (stable at every latency analysed)'))
    wall = doc['wall_time_s']
    if wall is None or not math.isfinite(wall):
        lines.append(f"  simulated {g('duration_s')} s (from the recording)")
    elif rt:
        # one real-time factor, the plant's (above); the command's wall time apart
        lines.append(f"  simulated {g('duration_s')} s; wall time of the command {wall:.2f} s "
                     f"(the nodes' start and end, the open-loop twin, the recording)"
                     + (f"; start-up before it {startup_s:.2f} s" if startup_s is not None else ''))
    else:
        lines.append(f"  simulated {g('duration_s')} s in {wall:.2f} s wall "
                     f"({doc['simulated_s_per_wall_s']:.3g} x real time"
                     + (f"; start-up before it {startup_s:.2f} s" if startup_s is not None else '')
                     + ")")
    if 'forward_power_peak_w' in m:
        lines.append(f"  forward power peak {m['forward_power_peak_w'] / 1e3:.4g} kW (the whole run)")
    lines.append(f"  field after {g('settle_s')} s: amplitude error RMS {g('amplitude_error_rel_rms')} "
                 f"(rel), phase error RMS {g('phase_error_deg_rms')} deg; settling time "
                 + (f"{g('settling_time_s')} s" if g('settling_time_s') != 'n/a'
                    else 'n/a (not settled within the run)'))
    lines.append(f"  detuning: RMS {g('detuning_rms_hz')} Hz, peak {g('detuning_peak_hz')} Hz, "
                 f"line {g('line_amplitude_hz')} Hz"
                 + (f"; open loop RMS {g('open_loop_detuning_rms_hz')} Hz, suppression "
                    f"x{g('suppression_factor', '{:.3g}')}" if 'suppression_factor' in m else ''))
    if 'suppression_factor_sd' in m:
        lines.append(f"  about its mean {g('detuning_mean_hz', '{:+.3g}')} Hz (the front end's "
                     f"calibration offset): SD {g('detuning_sd_hz')} Hz, open loop "
                     f"{g('open_loop_detuning_sd_hz')} Hz, suppression of the fluctuation "
                     f"x{g('suppression_factor_sd', '{:.3g}')}")
    return '\n'.join(lines)


def _json_default(o):
    try:
        return float(o)
    except Exception:  # noqa: BLE001
        return str(o)
