/* The hardware a port provides: a handful of functions behind one table.
 *
 * The core calls nothing else but its link (link.h: the station's UART or
 * CAN is not part of the HAL). Every function gets the port's ctx back.
 * Contracts (firmware/README.md has the long form):
 *
 *  flash_read   copy len bytes at flash offset addr into buf. 0, <0, or
 *               IMUCAL_EECC when a program unit in the range failed its ECC
 *               check (STM32G4/L4/WB/H7: a unit torn by a power loss; the
 *               port catches the NMI / ECCD flag and returns this instead).
 *               The core then reads unit by unit and treats the slot as
 *               invalid.
 *  flash_erase  erase [addr, addr + len) to 0xFF: one erase unit of
 *               imucal_nvm_layout_t (the whole region when erase_unit is 0).
 *               May block for the unit's erase time; the core sent
 *               responsePending and kicked the watchdog first. 0, or
 *               IMUCAL_EFLASH on failure (or IMUCAL_EPOWER, host builds).
 *  flash_program program len bytes at addr, in address order, into erased
 *               flash (bits only go 1 -> 0). addr and len are whole program
 *               units; no unit is programmed twice between erases. 0,
 *               IMUCAL_EFLASH on failure
 *               (the region may be partly written), or IMUCAL_EPOWER when the
 *               port emulates a power loss (host builds): the core then sends
 *               nothing more and reboots.
 *  now_us       a monotonic microsecond clock (64-bit, never wraps), used
 *               inside long operations (COMMIT's responsePending).
 *  sensor_read  the newest reading of the IMU in raw LSBs for the sample
 *               due at t_us (boot-relative microseconds); IMUCAL_EAGAIN when
 *               no reading is available (the sample then carries -32768,
 *               "read failed", SPEC §3).
 *  reset        restart the MCU (SYSRESETREQ); after an ECUReset only once
 *               the link has sent the answer (link.h busy reads 0), so the
 *               port waits only for its UART's shift register (TC). A port
 *               that returns from it (host builds) has the core reboot in
 *               place instead.
 *  random       fill buf with len unpredictable bytes (TRNG); used for
 *               SecurityAccess seeds only.
 *  kick         refresh the watchdog (IWDG->KR = 0xAAAA), or NULL. Called in
 *               imucal_board_poll, every 64 field readings and before every
 *               step of a commit, so a watchdog period of one erase unit's
 *               time plus a margin is enough.
 */
#ifndef IMUCAL_HAL_H
#define IMUCAL_HAL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* One raw reading of the IMU as the sensor delivers it. */
typedef struct {
    int16_t temp;     /* 0.01 degC / LSB (identity temp_lsb) */
    int16_t gyro[3];  /* identity gyro_lsb */
    int16_t accel[3]; /* identity accel_lsb */
    uint8_t flags;    /* IMUCAL_SENSOR_SATURATED when the part clipped an axis */
} imucal_reading_t;

#define IMUCAL_SENSOR_SATURATED 0x01u

typedef enum {
    IMUCAL_RESET_REQUESTED = 0, /* ECUReset */
    IMUCAL_RESET_POWER_LOST = 1 /* flash_program returned IMUCAL_EPOWER */
} imucal_reset_kind_t;

typedef struct {
    int (*flash_read)(void *ctx, uint32_t addr, uint8_t *buf, size_t len);
    int (*flash_erase)(void *ctx, uint32_t addr, size_t len);
    int (*flash_program)(void *ctx, uint32_t addr, const uint8_t *data, size_t len);
    uint64_t (*now_us)(void *ctx);
    int (*sensor_read)(void *ctx, uint64_t t_us, imucal_reading_t *out);
    void (*reset)(void *ctx, imucal_reset_kind_t kind);
    void (*random)(void *ctx, uint8_t *buf, size_t len);
    void *ctx;
    void (*kick)(void *ctx); /* last, so older positional tables still build */
} imucal_hal_t;

#ifdef __cplusplus
}
#endif

#endif
