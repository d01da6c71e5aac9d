/* The real-time floor of this machine: how late a periodic wake-up is, with nothing else to do.
 *
 * A loop sleeps to absolute deadlines (clock_nanosleep TIMER_ABSTIME on CLOCK_MONOTONIC) every
 * PERIOD_NS and measures how late it woke against each deadline.  Optionally under SCHED_FIFO
 * (priority PRIO), with mlockall, a 1 ns timer slack and pinned to one CPU, as the cavity
 * node's real-time loop asks for.  Compiled and run by benchmarks/realtime.py with the system cc:
 *
 *     cc -O2 -o rt_floor rt_floor.c && ./rt_floor SECONDS PERIOD_NS PRIO CPU
 *
 * PRIO 0: SCHED_OTHER; CPU -1: not pinned.  Prints one JSON line: the settings in force (or why
 * not), wake-ups, lateness p50 / p99 / p99.99 / max [us], wake-ups more than 1 ms late, and
 * the raw histogram (1 us bins up to 100 ms) for the benchmark's figure.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <time.h>

#define NBINS 100000 /* 1 us bins, 0 .. 100 ms */

static long long now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

static double pct(const unsigned *hist, long n, double q)
{
    long want = (long)(q * (double)(n - 1)), seen = 0;
    for (int i = 0; i < NBINS; i++) {
        seen += hist[i];
        if (seen > want)
            return (double)i;
    }
    return (double)NBINS;
}

int main(int argc, char **argv)
{
    double seconds = argc > 1 ? atof(argv[1]) : 10.0;
    long period = argc > 2 ? atol(argv[2]) : 100000;
    int prio = argc > 3 ? atoi(argv[3]) : 50;
    int cpu = argc > 4 ? atoi(argv[4]) : -1;
    static unsigned hist[NBINS];
    char fifo[96] = "off (priority 0)", mlock_s[96] = "on", pin[96] = "off";
    if (prio > 0) {
        struct sched_param sp = {.sched_priority = prio};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) == 0)
            snprintf(fifo, sizeof fifo, "on (priority %d)", prio);
        else
            snprintf(fifo, sizeof fifo, "off (%s)", strerror(errno));
    }
    if (mlockall(MCL_CURRENT | MCL_FUTURE) != 0)
        snprintf(mlock_s, sizeof mlock_s, "off (%s)", strerror(errno));
    prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0);
    if (cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(cpu, &set);
        if (sched_setaffinity(0, sizeof set, &set) == 0)
            snprintf(pin, sizeof pin, "cpu %d", cpu);
        else
            snprintf(pin, sizeof pin, "off (%s)", strerror(errno));
    }
    long n = (long)(seconds * 1e9 / (double)period), over_1ms = 0;
    long long due = now_ns() + 10000000LL, max_ns = 0;
    for (long i = 0; i < n; i++) {
        due += period;
        struct timespec ts = {.tv_sec = due / 1000000000LL, .tv_nsec = due % 1000000000LL};
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR)
            ;
        long long late = now_ns() - due;
        if (late < 0)
            late = 0;
        if (late > max_ns)
            max_ns = late;
        if (late > 1000000LL)
            over_1ms++;
        long bin = (long)(late / 1000);
        hist[bin < NBINS ? bin : NBINS - 1]++;
    }
    printf("{\"period_ns\": %ld, \"wakeups\": %ld, \"sched_fifo\": \"%s\", \"mlockall\": \"%s\", "
           "\"cpu\": \"%s\", \"p50_us\": %.0f, \"p99_us\": %.0f, \"p9999_us\": %.0f, "
           "\"max_us\": %.1f, \"over_1ms\": %ld, \"hist_us\": [",
           period, n, fifo, mlock_s, pin, pct(hist, n, 0.5), pct(hist, n, 0.99),
           pct(hist, n, 0.9999), (double)max_ns / 1e3, over_1ms);
    int last = 0;
    for (int i = 0; i < NBINS; i++)
        if (hist[i])
            last = i;
    for (int i = 0; i <= last; i++)
        printf(i ? ",%u" : "%u", hist[i]);
    printf("]}\n");
    return 0;
}
