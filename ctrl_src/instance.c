/* The FMI-version-neutral instance (instance.h). */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>
#include "instance.h"

static const char *state_name(int s) {
    switch (s) {
    case stInstantiated: return "Instantiated";
    case stInitializationMode: return "InitializationMode";
    case stStepMode: return "StepMode";
    case stTerminated: return "Terminated";
    default: return "Error";
    }
}

static void vlog(const void *env, InstLog log, const char *name, int st, const char *cat, const char *fmt,
                 va_list ap) {
    char buf[640], *q;
    if (!log) return;
    vsnprintf(buf, sizeof(buf), fmt, ap);
    for (q = buf; *q; q++)   /* FMI 2.0 importers treat the message as a format: no conversions left in it */
        if (*q == '%') *q = '#';
    log(env, name, st, cat, buf);
}

void inst_log_early(const void *env, InstLog log, const char *name, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(env, log, name, ST_ERROR, "logStatusError", fmt, ap);
    va_end(ap);
}

void inst_log(Instance *c, int st, const char *cat, const char *fmt, ...) {
    va_list ap;
    int on = st >= ST_ERROR ? c->log_errors : (st == ST_WARNING ? c->log_warnings : c->log_calls);
    if (!on) return;
    va_start(ap, fmt);
    vlog(c->env, c->log, c->name, st, cat, fmt, ap);
    va_end(ap);
}

int inst_error(Instance *c, const char *fmt, ...) {
    va_list ap;
    c->state = stError;
    if (!c->log_errors) return ST_ERROR;
    va_start(ap, fmt);
    vlog(c->env, c->log, c->name, ST_ERROR, "logStatusError", fmt, ap);
    va_end(ap);
    return ST_ERROR;
}

int inst_refuse(Instance *c, const char *fmt, ...) {
    va_list ap;
    if (!c->log_errors) return ST_ERROR;
    va_start(ap, fmt);
    vlog(c->env, c->log, c->name, ST_ERROR, "logStatusError", fmt, ap);
    va_end(ap);
    return ST_ERROR;
}

int inst_allowed(Instance *c, const char *fn, int mask) {
    if (!c) return 0;
    if (!(c->state & mask)) {
        inst_error(c, "%s: not allowed in state %s", fn, state_name(c->state));
        return 0;
    }
    return 1;
}

static void defaults(Instance *c) {
    c->start_time = c->time = 0.0;
    c->sample = 0;
    block_reset(c->block);
}

Instance *inst_new(const char *name, const void *env, InstLog log, InstAlloc alloc, InstRelease release,
                   int logging_on) {
    /* one block of memory: the instance, the block (aligned for long double), the name */
    const size_t head = (sizeof(Instance) + 63) / 64 * 64, body = (block_size() + 63) / 64 * 64;
    size_t len;
    Instance *c;
    if (!name) name = BLOCK_MODEL_IDENTIFIER;
    len = strlen(name) + 1;
    c = (Instance *)alloc(env, head + body + len);
    if (!c) return NULL;
    memset(c, 0, head + body + len);
    c->block = (Block *)((unsigned char *)c + head);
    c->name = (char *)c + head + body;
    memcpy(c->name, name, len);
    c->env = env;
    c->log = log;
    c->release = release;
    c->log_errors = c->log_warnings = 1;
    c->log_calls = logging_on ? 1 : 0;
    defaults(c);
    c->state = stInstantiated;
    return c;
}

void inst_free(Instance *c) {
    if (c) c->release(c->env, c);
}

int inst_set_debug_logging(Instance *c, const char *fn, int on, size_t n, const char *const cats[]) {
    size_t i;
    if (n == 0) { c->log_errors = c->log_warnings = c->log_calls = on ? 1 : 0; return ST_OK; }
    if (!cats) return inst_error(c, "%s: argument categories is NULL", fn);
    for (i = 0; i < n; i++) {
        if (cats[i] && !strcmp(cats[i], "logStatusError")) c->log_errors = on;
        else if (cats[i] && !strcmp(cats[i], "logStatusWarning")) c->log_warnings = on;
        else if (cats[i] && !strcmp(cats[i], "logCalls")) c->log_calls = on;
        else return inst_error(c, "%s: unknown category '%s' (known: logStatusWarning, logStatusError, logCalls)",
                               fn, cats[i] ? cats[i] : "(null)");
    }
    return ST_OK;
}

int inst_setup(Instance *c, const char *fn, double start, int stop_defined, double stop) {
    if (!isfinite(start)) return inst_error(c, "%s: startTime = %g must be finite", fn, start);
    if (stop_defined && !(stop >= start))
        return inst_error(c, "%s: stopTime = %g must be >= startTime = %g", fn, stop, start);
    c->start_time = c->time = start;
    return ST_OK;
}

int inst_enter_initialization(Instance *c, const char *fn) {
    (void)fn;
    c->state = stInitializationMode;
    return ST_OK;
}

int inst_exit_initialization(Instance *c, const char *fn) {
    char msg[400];
    c->state = stStepMode;
    if (BLOCK_SAMPLE_AT_END) {   /* a source's outputs at the start time are its sample 0 */
        int st = block_sample(c->block, 0, c->start_time, msg, (int)sizeof(msg));
        c->sample = 1;
        if (st >= ST_ERROR) return inst_error(c, "%s: %s", fn, msg);
    }
    return ST_OK;
}

int inst_terminate(Instance *c, const char *fn) {
    (void)fn;
    c->state = stTerminated;
    return ST_OK;
}

int inst_reset(Instance *c, const char *fn) {
    (void)fn;
    defaults(c);
    c->state = stInstantiated;
    return ST_OK;
}

#define ARGS(fn) do { \
        if (n == 0) return ST_OK; \
        if (!vr) return inst_error(c, "%s: argument vr is NULL", fn); \
        if (!v) return inst_error(c, "%s: argument value is NULL", fn); \
    } while (0)

static int phase(const Instance *c) {
    return (c->state & (stInstantiated | stInitializationMode)) ? BLOCK_BEFORE_INIT : BLOCK_RUNNING;
}

int inst_get_real(Instance *c, const char *fn, const unsigned int vr[], size_t n, double v[]) {
    size_t i;
    ARGS(fn);
    for (i = 0; i < n; i++) {
#ifdef BLOCK_VR_TIME
        if (vr[i] == BLOCK_VR_TIME) { v[i] = c->time; continue; }
#endif
        if (block_get_real(c->block, vr[i], &v[i]) != BLOCK_OK)
            return inst_error(c, "%s: unknown value reference %u", fn, vr[i]);
    }
    return ST_OK;
}

int inst_set_real(Instance *c, const char *fn, const unsigned int vr[], size_t n, const double v[]) {
    size_t i;
    char msg[400];
    ARGS(fn);
    for (i = 0; i < n; i++) {
        int r = block_set_real(c->block, vr[i], v[i], phase(c), msg, (int)sizeof(msg));
        if (r == BLOCK_UNKNOWN)
            return inst_error(c, "%s: value reference %u is not an input or tunable parameter", fn, vr[i]);
        if (r != BLOCK_OK) return inst_error(c, "%s: %s", fn, msg);
    }
    return ST_OK;
}

int inst_get_integer(Instance *c, const char *fn, const unsigned int vr[], size_t n, int v[]) {
    size_t i;
    ARGS(fn);
    for (i = 0; i < n; i++)
        if (block_get_integer(c->block, vr[i], &v[i]) != BLOCK_OK)
            return inst_error(c, "%s: unknown value reference %u", fn, vr[i]);
    return ST_OK;
}

int inst_set_integer(Instance *c, const char *fn, const unsigned int vr[], size_t n) {
    if (n == 0) return ST_OK;
    if (!vr) return inst_error(c, "%s: argument vr is NULL", fn);
    return inst_error(c, "%s: value reference %u is not settable (outputs and constants only)", fn, vr[0]);
}

int inst_get_boolean(Instance *c, const char *fn, const unsigned int vr[], size_t n, int v[]) {
    size_t i;
    ARGS(fn);
    for (i = 0; i < n; i++)
        if (block_get_boolean(c->block, vr[i], &v[i]) != BLOCK_OK)
            return inst_error(c, "%s: unknown value reference %u", fn, vr[i]);
    return ST_OK;
}

int inst_set_boolean(Instance *c, const char *fn, const unsigned int vr[], size_t n, const int v[]) {
    size_t i;
    char msg[400];
    ARGS(fn);
    for (i = 0; i < n; i++) {
        int r = block_set_boolean(c->block, vr[i], v[i], phase(c), msg, (int)sizeof(msg));
        if (r == BLOCK_UNKNOWN) return inst_error(c, "%s: unknown value reference %u", fn, vr[i]);
        if (r != BLOCK_OK) return inst_error(c, "%s: %s", fn, msg);
    }
    return ST_OK;
}

int inst_no_such_type(Instance *c, const char *fn, const unsigned int vr[], size_t n, const char *type) {
    if (n == 0) return ST_OK;
    return inst_error(c, "%s: this FMU has no %s variables (value reference %u)", fn, type, vr ? vr[0] : 0u);
}

int inst_do_step(Instance *c, const char *fn, double t, double h) {
    const double eps = 1e-9 * BLOCK_TAU_S, end = t + h;
    char msg[400];
    int worst = ST_OK;
    if (!(h > 0.0) || !isfinite(h))
        return inst_error(c, "%s: communicationStepSize = %g must be finite and > 0", fn, h);
    if (!isfinite(t) || fabs(t - c->time) > 1e-9 * (1.0 + fabs(c->time)))
        return inst_error(c, "%s: currentCommunicationPoint = %.17g does not match the FMU's time %.17g", fn, t,
                          c->time);
    for (;;) {   /* every sample of this step, each at its own t_k on the inputs held since t */
        const double tk = c->start_time + (double)c->sample * BLOCK_TAU_S;
        int st;
        if (BLOCK_SAMPLE_AT_END ? !(tk <= end + eps) : !(tk < end - eps)) break;
        st = block_sample(c->block, c->sample, tk, msg, (int)sizeof(msg));
        c->sample++;
        if (st >= ST_ERROR) {
            c->time = tk;
            return inst_error(c, "%s: t = %g: %s", fn, tk, msg);
        }
        if (st == ST_WARNING) {
            inst_log(c, ST_WARNING, "logStatusWarning", "%s: t = %g: %s", fn, tk, msg);
            worst = ST_WARNING;
        }
    }
    c->time = end;
    return worst;
}
