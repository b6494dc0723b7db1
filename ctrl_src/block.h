/* The sampled block inside an FMU built from ctrl_src/: what the FMI-version-neutral instance
 * (instance.c) calls. Two blocks implement it: the MPC controller (ctrl_block.c) and the
 * scenario's signal source (signals.c). A block computes only at its samples t_k = t0 + k tau_s
 * and holds its outputs in between; its variables are the generated enum of block_config.h. */
#ifndef QUADMPC_BLOCK_H
#define QUADMPC_BLOCK_H

#include "block_config.h"

/* return codes of block_set_* (block_sample returns BLOCK_OK, BLOCK_WARNING or BLOCK_ERROR) */
#define BLOCK_OK 0
#define BLOCK_WARNING 1
#define BLOCK_ERROR 3
#define BLOCK_UNKNOWN (-1)       /* no variable of this type with this value reference */
#define BLOCK_REFUSED (-2)       /* the message says why (not settable now, invalid value) */

/* phases a setter is called in */
#define BLOCK_BEFORE_INIT 0      /* instantiated or initialisation mode: fixed parameters settable */
#define BLOCK_RUNNING 1          /* step mode: inputs and tunable parameters only */

typedef struct Block Block;

unsigned long block_size(void);
/* Back to the start values (also lays out any internal workspace: call it first). */
void block_reset(Block *b);
int block_get_real(const Block *b, unsigned int vr, double *v);
int block_set_real(Block *b, unsigned int vr, double v, int phase, char *msg, int len);
int block_get_integer(const Block *b, unsigned int vr, int *v);
int block_get_boolean(const Block *b, unsigned int vr, int *v);
int block_set_boolean(Block *b, unsigned int vr, int v, int phase, char *msg, int len);
/* The sample k at time t (t0 + k tau_s) on the inputs set last; BLOCK_WARNING or BLOCK_ERROR
 * with a message in msg. */
int block_sample(Block *b, long k, double t, char *msg, int len);

#endif
