/* The scenario's signal source as the block of its FMU (block.h): a table of the signals sampled
 * at tau_s (generated into signals_data.h from the scenario: the plant's disturbance inputs and
 * the measurement noise), output at t the row of the last sample t_k <= t, the last row held
 * after the end. No inputs: its outputs at a communication point are its values there. */
#include <stddef.h>
#include "block.h"
#include "signals_data.h"

struct Block {
    long row;
};

unsigned long block_size(void) { return (unsigned long)sizeof(Block); }

void block_reset(Block *b) { b->row = 0; }

int block_get_real(const Block *b, unsigned int vr, double *v) {
    if (vr >= SIG_NOUT) return BLOCK_UNKNOWN;
    *v = sig_table[(size_t)b->row * SIG_NOUT + vr];
    return BLOCK_OK;
}

int block_set_real(Block *b, unsigned int vr, double v, int phase, char *msg, int len) {
    (void)b; (void)vr; (void)v; (void)phase; (void)msg; (void)len;
    return BLOCK_UNKNOWN;
}

int block_get_integer(const Block *b, unsigned int vr, int *v) {
    (void)b;
    if (vr != vr_samples) return BLOCK_UNKNOWN;
    *v = SIG_NROWS;
    return BLOCK_OK;
}

int block_get_boolean(const Block *b, unsigned int vr, int *v) {
    (void)b; (void)vr; (void)v;
    return BLOCK_UNKNOWN;
}

int block_set_boolean(Block *b, unsigned int vr, int v, int phase, char *msg, int len) {
    (void)b; (void)vr; (void)v; (void)phase; (void)msg; (void)len;
    return BLOCK_UNKNOWN;
}

int block_sample(Block *b, long k, double t, char *msg, int len) {
    (void)t; (void)msg; (void)len;
    b->row = k < SIG_NROWS ? k : SIG_NROWS - 1;
    return BLOCK_OK;
}
