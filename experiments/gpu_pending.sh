#!/usr/bin/env bash
# The GPU pieces still to run, in the order of what they decide, in one call (carry .whl):
#   DATS_COMMIT=$(git rev-parse --short HEAD) bash experiments/gpu_pending.sh
# Each piece starts only if the time left (GPU_PENDING_LIMIT seconds in all, default 560) covers
# its estimate, and runs bounded by what is left; what ran and what was skipped goes to
# $OUT/pending.txt. GPU_PENDING (default "target": the walker2d planner target's figures with
# the prefix looped over the delay's steps only, on an H100)
# picks and orders the pieces; the times
# are what each took on an H200 on 2026-12-19 (commit e586499) unless dated, wheel install and
# compiles included, or a guess:
#   rollout  #7: the activations-in-registers whole-horizon kernel (checked against a float32
#            step loop, then planner ms per action beside the smem kernel), 102 s (ran: slower)
#   ptxas    #7: what the whole-horizon kernel's time goes to: compiled with ptxas's verbose
#            report and the SASS, checked and timed as in rollout, at 128 rows for smem (3
#            slots) with swish exact or through tanh (the default) and each chunk's MMAs serial
#            or overlapping the next wait (the default), and registers (5 slots) with the
#            defaults (PTXAS_CASES overrides the list; fields 7-8 pick the state's place and
#            piecewise stores); registers, spill bytes and local loads and stores per kernel
#            from benchmarks/ptxas_report.py into ptxas.json (74 s for two cases on an H200,
#            2026-12-20: benchmarks/results/*_h200_0920530*, *_h200_daf089a*)
#   fastplan #7: planner ms per action (walker2d, n = 4, 1 seed) in one process: TSinf with
#            wgmma-rollout, and E with the per-step wgmma kernel (the paper preset's setting),
#            each by default (swish through tanh, overlapping MMAs), with swish exact and
#            serial MMAs, with swish on packed bf16 pairs, and (TSinf) with half chunks, plain
#            and staggered (78 s for the first four on an H200, 2026-12-20: the options 11-13%
#            faster; a TSinf case compiles in about 19 s); FASTPLAN_CASES picks some of
#            W W_PLAIN W_BF W_HALF W_STAG E E_PLAIN E_BF (W: TSinf, E: E; the default: all)
#   variants #7: the per-step kernel (the paper preset's E planner) in its eight variants (swish
#            exact/tanh, MMAs serial/overlap, activations stored whole/64 columns at a time;
#            biases folded into the ring, the default since 2026-12-21, or apart) at walker2d
#            TSinf and pendulum e2e rows, with each kernel's ptxas registers and spills
#            (benchmarks/wgmma_variants.py; ~100 s, a guess); VARIANTS (its --variant values,
#            space-separated; default "tanh,overlap,whole,folded", the kernel's defaults; add
#            "tanh,overlap,whole,product" for separate biases; "": the script's ten) picks
#            some, VARIANT_ROWS (default "64 128") the rows per instance and VARIANT_SLOTS
#            (default "0 2 3": the most that fit, 4 for pendulum at 128 rows, then 2 and 3)
#            the ring slots
#   train    #7: is the ensemble's training step launch-bound? benchmarks/model_training.py at
#            batch 32 for 1 and the e2e's 10 vmapped seeds, with XLA's default command buffers
#            and with the while loops captured too (--xla_gpu_enable_command_buffer=+WHILE,
#            +CONDITIONAL), one process each (~60 s, a guess); the H200 e2e at daf089a spent
#            0.19 ms a step at 10 seeds
#   pendprof #7: the pendulum e2e's planner (E, P 1, 10 vmapped seeds, wgmma bf16 with the
#            kernel's defaults; H 50 after the n = 1 prefix, as benchmarks/README's earlier
#            "pendulum x10" rows, where the e2e rolls 49 steps after it since 2026-12-21
#            (min_delay: the 50th is scored by no candidate), so 51 model steps a CEM
#            iteration against 50; the prefix's buffer holds 1 action, as in the e2e, where
#            the benchmark's default of 16 adds 15 discarded model steps a plan) traced with
#            jax.profiler at 128 and 64 rows (PENDPROF_ROWS), and at 128 rows with the horizon loop unrolled 2 steps
#            (PENDPROF_UNROLL; "" skips it: does one step's output fusion then merge with the
#            next step's input pad/cast?): kernels per plan, GPU busy and idle time, the top
#            kernels, so that the per-step kernel's share of a planning step is measured, not
#            reckoned (benchmarks/profile_planner.py --profile-case; ~80 s, a guess)
#   profile  #7: where the whole-horizon kernel's time goes, from its own clock: Mosaic GPU's
#            profiler records each warp group's named regions (chunk_wait, mma_wait, swish,
#            slot_wait, ...) at 128 rows with 3 slots (2 steps fit), 64 rows with 3 (30 steps)
#            and 128 rows with 2 (16 steps), 128 rows, 3 slots with swish="tanh-bf16", and
#            128 rows with 5 slots of half chunks, plain and staggered (4 steps), summed per
#            region and chunk (benchmarks/wgmma_rollout_profile.py; raw traces
#            under $OUT/traces; ~120 s, a guess; two compiles a case); PROFILE_CASES (its
#            --case values, space-separated) picks others
#   graphs   #7: do XLA's command buffers around the planner's while loops (CUDA graphs with
#            conditional nodes: --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL) take the
#            launch gaps out of the pendulum e2e's planner (the one pendprof traces, 128 rows)?
#            ms per call with XLA's default flags and with the loops captured, one process
#            each (flags are read once a process; ~80 s, a guess). If the captured loops are 5%
#            or more faster, the e2efast and e2e pieces after it run with those XLA_FLAGS (the
#            run's config records them; pending.txt says so)
#   target   #7: the planner target's problem (walker2d, TSinf, P 20, n = 4, wgmma-rollout bf16,
#            128 rows): first benchmarks/wgmma_rollout_check.py (the kernel's states against a
#            float32 step loop, and its time alone: since 2026-12-21 it bounds the log-variance
#            and adds noise on the state's 32 columns only, not yet run on a card), then
#            benchmarks/prefix_loop.py (the prefix over the delay's 4 steps in a
#            traced-length loop, in a fixed-length scan under min_delay 4 since dfb0e49, and the
#            masked scan over the whole buffer, for buffers of 4 and 16 rows), then 10 / 100
#            vmapped seeds at a 4-row buffer, then benchmarks/peer_mbrl_lib.py beside mbrl-lib
#            (carry .whl-peer too; TSinf with wgmma-rollout, E with the per-step wgmma kernel at
#            unroll 30) (ran at 8388ee5 without the fixed-length case: 160 s on an H100,
#            benchmarks/results/target_h100_8388ee5/; the static case adds ~25 s)
#   peer     #7: target's last part alone: benchmarks/peer_mbrl_lib.py beside mbrl-lib (carry
#            .whl-peer), ours with the prefix as a run at delay 4 plans it since 2026-12-21 (a
#            4-action buffer in a fixed-length scan; target's timed a 16-action buffer in a
#            traced loop); PEER_OURS sets the --ours specs timed between bf16's and E's
#            (default the fp8 kernel, "wgmma-rollout,float8_e4m3fn,1,128,8"; e.g.
#            "wgmma-rollout,bfloat16,1,128,8,smem,pipelined"); PEER_PLANS=10 times ours as a
#            trial plans (prepared weights, 10 plans a device loop; since 2026-12-24) (~100 s,
#            a guess)
#   ab       #7: the target problem's whole-horizon kernel with whole chunks (the default until
#            2026-12-21; staggered half chunks since),
#            staggered half chunks and pipelined ones (stagger "across": each layer's right
#            half's swish also during the next layer's first MMAs; written 2026-12-21), first
#            checked against float32 on the card (wgmma_rollout_check.py), then timed in turn
#            in one process (benchmarks/ab_planner.py, 10 rounds of 30 calls; the prefix as a
#            delay-4 run plans it; --same-actions 0). Ran at 8472f81 (H200) with half chunks
#            in place of pipelined: x1.023 for half chunks, x0.965 staggered (faster in 10/10
#            rounds), actions identical (~150 s, a guess). AB_CASES ("|"-separated JSON
#            ab_planner cases), AB_CHECK (wgmma_rollout_check.py case fields after
#            128,0,2000,smem; "none" skips the check) and AB_TOL (--same-actions; "" checks
#            none) pick others; e.g. what the second session of 2026-12-22 wrote: packing once
#            a trial, draws during the heads, the narrow padding, and the narrow padding's
#            plans against float32 (ran on an H200 at e9a3e94 as '{}|{"hidden_multiple": 16}|
#            {"prepared": true, "plans_per_call": 10}|{"draws": "kernel-early"}': 186 s for the
#            ab part, plans skipped for time; benchmarks/results/ab_h200_e9a3e94/):
#            AB_CHECK=none AB_CASES='{}|{"prepared": true}|{"draws": "kernel-early"}|{"hidden_multiple": 16}|{"hidden_multiple": 16, "draws": "kernel-early"}'
#            AB_TOL="" PLAN_CHUNKS="whole,hidden_multiple=16" GPU_PENDING="ab plans"
#   outside  #7: the target planner's work outside the whole-horizon kernel: the noise draws
#            timed in turn (benchmarks/noise_draws.py), the planner traced with the top 60
#            kernels at CEM_UNROLLS (default "1 5": CEM iterations per device-loop step) with
#            XLA's optimised HLO (the 4 largest modules in hlo.tgz), and the unrolled CEM timed
#            in turn against the loop, same actions (~150 s, a guess); OUTSIDE_KEYS adds
#            planner keys to the traced cases
#   planprof #7: the target planner (as ab times it) traced with jax.profiler: kernels per
#            plan, GPU busy and idle time, the top kernels, and the idle stretches charged to
#            the kernel after each (benchmarking.kernel_gaps), so that the work outside the
#            whole-horizon kernel is measured, not reckoned; once a plan a call, and (since
#            2026-12-24) from prepared weights with 10 plans a call in a device loop, as a
#            trial plans (PLANPROF_CASES: "|"-separated JSON fields appended to the case;
#            ~90 s, a guess)
#   fp8      #7: the whole-horizon kernel on fp8 operands (dats_jax.models.fp8_rollout; H100,
#            2026-12-25, 49f3c9a: correct; unstaggered with the compute warp groups taking
#            turns, the default since, x0.968 of staggered's plan time): first the kernel alone
#            beside the bf16 one, timed in turn over 10 rounds, with FP8_VARIANTS
#            (fp8_rollout_check.py --variants; default "states32", the planner's default
#            since f6693cc; at 83a6984 the piece ran out of time before the planner), their
#            states against float32 and the fp8 kernel's against the XLA fp8 emulation; then
#            the fp8 kernel's regions traced (wgmma_rollout_profile.py --fp8, 128 rows, 8
#            steps, unstaggered and staggered); then the target planner in turn at 10 plans a
#            call from prepared weights: bf16, fp8, and fp8 staggered (ab_planner.py); then the
#            fp8 planner's plans against float32 with a model trained on walker2d-mbbl
#            (wgmma_rollout_check.py --plans whole,fp8 --plans-trained; needs .whl's MJX)
#            (over 269 s: on an H200 at 83a6984 the kernel part with three variants and the
#            trace took that, leaving no time for the rest; run it alone)
#   states32 #7: the fp8 kernel packed with 32 state columns (PlannerConfig.state_columns;
#            the kernel alone x0.971 and x0.905 of 64 columns' time on an H200 at 83a6984 and
#            778466f, 2 slots; the planner x0.946 on an H100 at 73d5dc5, the default since):
#            the target planner at 10 plans a call from prepared weights, fp8 (32 columns), fp8
#            with 64 and bf16 (ab_planner.py), then the kernel alone with 32 columns at 2 and 4
#            slots (fp8_rollout_check.py) (130 s on an H100 at 73d5dc5 with two planner cases)
#   narrow   #7: the fp8 kernel with its hidden layers padded to 224 instead of 256 (pack's
#            hidden_multiple=NARROW: N 224 a product, a layer's last chunk at K 96, the ring
#            and activations in the 32-byte swizzle, which Mosaic GPU needs for slices of 224
#            and 96), beside the 32-byte swizzle alone at 256 (swizzle32), so that the
#            swizzle's cost and the padding's saving come apart, and swish "linear" (an
#            ablation: no activation, to bound what any cheaper swish could save): the kernel
#            alone, 10 rounds, bounded at 200 s (fp8_rollout_check.py; NARROW_VARIANTS,
#            at c5b989d "states32 states32+swizzle32 states32+narrow states32+linear", since
#            the narrow layout with and without the ablations linear and zero, every
#            activation 0, so that linear against zero times the arithmetic and conversion
#            apart from the stores); then, unless NARROW_TRACE=0, the kernel's clock with
#            swish tanh, linear and zero
#            (wgmma_rollout_profile.py --fp8, 8 steps, bounded at 120 s; at c5b989d the script
#            refused swish linear, since fixed, so it has not run), then, unless NARROW_AB=0, the target planner
#            at 10 plans a call from prepared weights, fp8 (narrow, the default since) and fp8
#            at 256 (PlannerConfig.hidden_multiple 64; ab_planner.py). 176 s for the kernel
#            part and the planner on an H200 at c5b989d (narrow x0.967 of 256 in the planner).
#            Since 2026-12-25 (fifth session) the kernel part also times the narrow layout with
#            its states carried in registers (carry), its noise drawn while the last hidden
#            layer multiplies (early) and both, and traces tanh, linear, zero and both at the
#            planner's layout (--fp8-layout planner), and tanh at 64 rows (one compute warp
#            group an instance: its regions without the other's); NARROW_AB_CARRY=1 times the
#            planner with both (carry_states, draws kernel-early) and with the candidate layout
#            (candidate_actions: the action operand one row a candidate) instead of 256 units.
#            Ran at 686685f on an H200 with NARROW_AB_CARRY=1, then peer: 322 s in all (both
#            x0.899 and candidates x0.944 in the planner; all three, the fp8 default since,
#            x0.872 in a second call: benchmarks/results/carry_h200_686685f/). Since, the
#            kernel's defaults carry and draw early, so its variants time them off (nocarry,
#            late) and 4 ring slots (slots4) beside the defaults
#   paired   #7: the fp8 kernel's paired draws (paired_draws: Box-Muller's cosine and sine
#            from each hash, half the hashes) and live units (live_hidden: each layer's swish
#            for the 200 units only, zeros stored in the padding to 224; both 2026-12-25,
#            sixth session): the kernel alone at the planner's layout with neither, each and
#            both (each against references on its own draws), traced with the carried states
#            and early draws with neither and each, and the planner A/B at 10 plans a call,
#            with a last case at 50 plans a call (is part of a call's time per call, not per
#            plan?) (~300 s, a guess)
#   fp8e2e   #7: the fp8 planner end to end: walker2d-mbbl, paper preset, n = 1, TSinf P 20
#            on the whole-horizon kernel, 2 trials of 1,000 steps, 1 seed, bf16 then fp8 operands
#            (benchmarks/gpu_e2e.sh's walker part): wall per trial and returns, so that fp8's
#            plans are seen driving the plant before it could be the planner's default
#            (2026-12-25, sixth session, not yet run; ~250 s, a guess)
#   nsample  #7: the fp8 kernel's sample for S rounded up to 8 columns (narrow_sample: 24 of
#            walker2d's 32 drawn columns, the same states; 2026-12-25, sixth session, untimed)
#            and 4 ring slots, each beside the planner's defaults (paired draws, live units),
#            the kernel alone and traced (~150 s, a guess)
#   defaults #7: the fp8 planner with its defaults (paired draws and live units on since
#            2026-12-25, sixth session) against the same with both off, at 10 plans a call,
#            and the defaults at 50 plans a call (the part of a call's time that is per call),
#            timed in turn (~150 s, a guess)
#   actions  #7: the fp8 kernel's action operand made by XLA an fp8 at a time (pad, the
#            wrapper's way) or four to a uint32 word (words), the same bytes, and bf16's for
#            comparison, 50 a device loop (benchmarks/fp8_actions.py; 15 s on an H200 at
#            c5b989d, where all three took 24-26 us an operand: the loop's overhead hides them)
#   poly     #7: the fp8 kernel's swish on the FMA pipes only (swish "poly-f16": a polynomial
#            on float16 pairs, dats_jax.models.poly_swish; "half-poly": half a layer's columns
#            through tanh, half through the polynomial): the kernel alone (fp8_rollout_check.py,
#            10 rounds, bounded at 200 s; POLY_VARIANTS, default "poly-f16 half-poly"). At
#            778466f on an H200 this piece also timed the planner with them (536 s in all):
#            both slower and less accurate (benchmarks/results/poly_h200_778466f/), so the
#            planner no longer takes them
#   turns    #7: the bf16 whole-horizon kernel with its compute warp groups taking turns
#            (pingpong; hand-over fixed at 45c4812 after a stall at 1c4d80c; never run since):
#            first the kernel alone (fp8_rollout_check.py --bf16-turns, 8 rounds, bounded at
#            150 s in case it still stalls: bf16 default, with turns, whole chunks, whole with
#            turns, fp8), then the target planner in turn at 10 plans a call from prepared
#            weights: bf16, bf16 with turns, bf16 whole with turns (ab_planner.py) (~250 s, a
#            guess)
#   fp8sass  #7: what the fp8 kernel issues: fp8_rollout_check.py (2 rounds; its defaults and
#            FP8SASS_VARIANTS, default "tanh-f16") compiled with ptxas's verbose report and the
#            SASS, then benchmarks/ptxas_report.py: registers, spills and each kernel's opcode
#            counts (MUFU, F2FP, STS, FFMA, ...) into fp8_ptxas.json, beside the bf16 kernel's
#            (the trace at c888ea0 put the swish at 44% of a step, ~12 instructions an
#            element, and MMA waits at 2.5%; ~60 s, a guess)
#   statebuf #7: the whole-horizon kernel alone (walker2d sizes, 128 rows, staggered halves)
#            with its states' buffer in swizzled 16-column tiles (the default since 2026-12-24)
#            and row-major (before), timed in turn over 10 rounds, each checked against
#            float32 (wgmma_rollout_check.py --rounds; 50 s on a warm H200 at e9a3e94)
#   plans    #7: the whole-horizon kernel's plans against full-float32 plans (walker2d TSinf,
#            P 20, 8 random states; benchmarking.precision_check via wgmma_rollout_check.py
#            --plans), for the chunk layouts PLAN_CHUNKS (default "default whole pipelined";
#            an entry LAYOUT,SWISH also picks the swish, e.g. "default,tanh-bf16"):
#            first-action difference and return gap beside two float32 plans' (~120 s, a guess);
#            PLANS_TRAINED=walker2d-mbbl plans with a model trained on that task's random-action
#            transitions instead of a fresh model, whose predictions (about 0.005) leave plans
#            blind to precision (since 2026-12-24; ~60 s more, a guess)
#   walker   #7: walker2d-mbbl wall per 1,000 env steps for 1 and 10 seeds (benchmarks/gpu_e2e.sh's
#            walker part: paper preset, n = 1, 2 trials of 1,000 steps) with the e2e's planner
#            (the per-step wgmma kernel, tanh swish, overlapping MMAs, E2E_UNROLL) (last
#            measured at 7ae2bf7 with fused-split: 15.0-17.7 s / 23.1 s; ~300 s, a guess)
#   unroll   #7: the pendulum e2e's planner (pendprof's, 128 rows, untraced) with the horizon
#            loop unrolled UNROLLS steps an iteration (default "1 2 5 10"), one process: compile
#            s and ms per call each; benchmarks/pick_case.py picks the least compile + 10,000
#            calls (the e2e's plans), and the e2efast and e2e pieces after it plan with it
#            (ran: H100, bc8a04a, 41 s for 1 2 5 10: 10.96 / 10.39 / 10.13 / 9.96 ms a call,
#            each compiled in about 6 s; 25 and 50 in another process: 10.17 / 9.72 ms, 6.9 /
#            12.0 s; benchmarks/results/e2e_pendulum_unroll_h100_bc8a04a/)
#   startup  #7: the e2e's stages before its first learning trial, one after the other
#            (benchmarks/startup.py: import, backend, experiment, init, the training step's and
#            the planner's compiles, trial 0; ran: H100, bc8a04a, 23 s: 3.8 / 0.4 / 0.9 / 1.8 /
#            4.2 / 8.1 / 1.0 s)
#   ahead    #7: what compiling ahead saves (--compile-ahead on: trial 1's training step and
#            planner compile on background threads from the start, beside trial 0 and each
#            other): the paper's pendulum run cut to 2 learning trials, off, on, off, on, each
#            one process; wall times in each pendulum-ahead-*.tgz's wall.txt (~150 s, a guess)
#   e2efast  #7: the paper's pendulum run (pendulum-mbbl, DATS n = 1, paper preset, 10 seeds) with
#            the wgmma planner at 128 rows and --planner-swish tanh --planner-mma overlap: wall
#            time (target 120 s) and returns (ran: 157 s on an H200, 2026-12-20, commit
#            daf089a; 130 s on an H100 at 8a2231c, and 117 s with --planner-unroll 10, now
#            E2E_UNROLL's default; the two need GPU_PENDING_LIMIT=470 or more)
#   e2e      #7: the same with swish exact and serial MMAs, the baseline on the same card (ran:
#            174 s, same returns: benchmarks/results/e2e_pendulum_wgmma_tanh_overlap_h200_daf089a)
#   table1   #8: Table 1's DATS matrix at the paper's sizes (the RTAC row ran on the CPU), 174 s
#            (ran: results/table1_pendulum-mbbl_paper_h200)
#   wpets    #8: W-PETS on the swing-up at the paper's sizes, 188 s (ran: fig3_pendulum/wpets-d1)
#   plant    #8: the walker2d-mbbl and ant-mbbl plant steps (one copy, 1000 steps): gymnasium's
#            contacts with the converged and with brax's solver, and brax's contacts and solver,
#            340 s (ran: benchmarks/results/plant_steps_h200_e586499.json)
#   oracle   #8: is Walker2d's fall after ~200 steps the planner's? The quick preset's CEM
#            (100/10/3, horizon 15) planning with the plant itself (walker2d-mbbl, converged
#            solver), 4 episodes of 300 steps at n = 1, with fall steps and the states (on the
#            CPU one 1000-step episode fell at step ~85). On the H200 it ran at 1.0 s a step
#            after about 60 s of setup and compile and reached step 265 of 300 in a 320 s call,
#            so ~370 s; n = 8 needs a call of its own (ORACLE_DELAY=8). Both oracle pieces run
#            with --resume: a call cut off mid-row leaves OUT.partial.npz under $OUT; copy that
#            call's oracle*.json/.npz files into .oracle/ (ignored), carry it, and the next call
#            continues the row from its last saved chunk
#   oracle30 #8 (answered on the CPU instead, 2026-12-20: oracle_horizon.py --model native,
#            experiments/RESULTS.md): the paper's CEM (500/50/5) at horizon 30 with the plant
#            (walker2d-mbbl), 4
#            episodes of 120 steps at n = ORACLE_DELAY (default 8; on the CPU the quick CEM at
#            horizon 30 recovered at n = 1 and fell at n = 8, one 150-step episode each): about
#            3.3x oracle's sequential plant steps, so ~3.3 s a step, ~460 s (a guess)
set -uo pipefail
limit=${GPU_PENDING_LIMIT:-560}
export DATS_COMMIT=${DATS_COMMIT:-unknown}
PLANNER=(--planner-kernel wgmma --planner-dtype bfloat16 --planner-block-rows 128)
# the e2e's planner as a profile_planner.py case (rows per instance added by each piece)
E2E_CASE='"problem": "pendulum", "propagation": "expectation", "particles": 1, "seeds": 10'
E2E_CASE="$E2E_CASE"', "delay": 1, "max_delay": 1, "kernel": "wgmma", "compute_dtype": "bfloat16"'
left() { echo $((limit - SECONDS)); }
peer() {  # benchmarks/peer_mbrl_lib.py beside mbrl-lib (.whl-peer carried), in the time left
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site .whl-peer/*.whl
  timeout $(($(left) - 5)) python3 benchmarks/peer_mbrl_lib.py --propagations tsinf expectation \
    --ours wgmma-rollout,bfloat16,1,128,8 ${PEER_OURS:-wgmma-rollout,float8_e4m3fn,1,128,8} \
    wgmma,bfloat16,30,128,8 \
    --plans-per-call "${PEER_PLANS:-1}" --out "$OUT/peer.json" 2>&1 \
    | grep -v -i warn | tail -n 8 | cut -c1-300
}
resume_oracle() {  # an earlier call's oracle files, carried in .oracle/, continue there
  if [ -d .oracle ]; then cp .oracle/oracle* "$OUT"/ 2>/dev/null; fi; return 0
}
piece() {  # NAME ESTIMATE: true when the piece fits in the time left
  if [ "$(left)" -ge "$2" ]; then echo "$1: start at $SECONDS s" >> "$OUT/pending.txt"; return 0; fi
  echo "$1: skipped at $SECONDS s (needs $2 s, $(left) s left)" >> "$OUT/pending.txt"; return 1
}
WHILE_FLAGS="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
E2E_FLAGS=${XLA_FLAGS:-}   # what the e2e pieces run with; graphs may change it
# the e2e's `dats-jax train` options (e2efast's kernel options added), also startup's
E2E_RUN=(--algo dats --env pendulum-mbbl --delay 1 --preset paper --seeds 10 "${PLANNER[@]}")
FAST=(--planner-swish tanh --planner-mma overlap)
E2E_UNROLL=${E2E_UNROLL:-10}  # the e2e planner's horizon steps a loop iteration (unroll may change it):
# 10 since bc8a04a, where it took the H100 e2e from 127 to 117 s on one machine
for p in ${GPU_PENDING:-target}; do
  case $p in
    rollout) piece rollout 130 && ROLLOUT_CASES="128,0,2000,registers" ROLLOUT_PEER=0 \
      ROLLOUT_CHECK_LIMIT=50 ROLLOUT_PLANNER_LIMIT=60 bash benchmarks/gpu_rollout.sh 2>&1 \
      | tee "$OUT/rollout_log.txt" ;;
    ptxas) piece ptxas 120 && { . benchmarks/gpu_setup.sh; mkdir -p "$OUT/mosaic"
      MOSAIC_GPU_DUMP_PTXAS=1 MOSAIC_GPU_DUMP_SASS=1 MOSAIC_GPU_DUMP_TO="$OUT/mosaic" \
      timeout $(($(left) - 10)) python3 benchmarks/wgmma_rollout_check.py \
      $(for c in ${PTXAS_CASES:-smem,exact,serial smem smem,tanh,serial smem,exact,overlap \
        registers}; do echo --case 128,0,2000,$c; done) \
      --out "$OUT/ptxas_check.json" > "$OUT/ptxas_log.txt" 2>&1
      python3 benchmarks/ptxas_report.py "$OUT/mosaic" "$OUT/ptxas_log.txt" \
        --out "$OUT/ptxas.json" 2>&1 | tee "$OUT/ptxas_summary.txt" | head -40
      grep -E "wgmma-rollout|Error" "$OUT/ptxas_log.txt" | cut -c1-400
      gzip -q -r "$OUT/mosaic" 2>/dev/null; du -sh "$OUT/mosaic"; } ;;
    fastplan) piece fastplan 100 && { . benchmarks/gpu_setup.sh
      W='"problem": "walker2d", "compute_dtype": "bfloat16", "propagation": "tsinf", '
      W+='"kernel": "wgmma-rollout", "block_rows": 128'
      E='"problem": "walker2d", "compute_dtype": "bfloat16", "propagation": "expectation", '
      E+='"particles": 1, "kernel": "wgmma", "block_rows": 128'
      PLAIN='"swish": "exact", "mma": "serial"'   # the defaults are tanh and overlap
      BF='"swish": "tanh-bf16"'                    # experimental: swish on packed bf16 pairs
      HALF='"half_chunks": true'                   # chunks as halves, 6 slots, not staggered
      STAG="$HALF"', "stagger": true'              # and each layer's left swish staggered
      # (since 2026-12-21 the default at walker2d sizes: W and W_STAG are the same program)
      declare -A CASE=([W]="{$W}" [W_PLAIN]="{$W, $PLAIN}" [W_BF]="{$W, $BF}"
        [W_HALF]="{$W, $HALF}" [W_STAG]="{$W, $STAG}" [E]="{$E}" [E_PLAIN]="{$E, $PLAIN}"
        [E_BF]="{$E, $BF}")
      args=(); for c in ${FASTPLAN_CASES:-W W_PLAIN W_BF W_HALF W_STAG E E_PLAIN E_BF}; do
        args+=(--case "${CASE[$c]:?unknown FASTPLAN_CASES entry $c}"); done
      timeout $(($(left) - 5)) python3 benchmarks/profile_planner.py \
        --out "$OUT/fastplan_planner.jsonl" "${args[@]}" 2>&1 | grep sweep | cut -c1-400; } ;;
    variants) piece variants 120 && { . benchmarks/gpu_setup.sh; mkdir -p "$OUT/mosaic_variants"
      MOSAIC_GPU_DUMP_PTXAS=1 MOSAIC_GPU_DUMP_TO="$OUT/mosaic_variants" \
        timeout $(($(left) - 10)) python3 benchmarks/wgmma_variants.py \
        $(for v in ${VARIANTS-tanh,overlap,whole,folded}; do echo --variant $v; done) \
        --block-rows ${VARIANT_ROWS:-64 128} --slots ${VARIANT_SLOTS:-0 2 3} \
        --out "$OUT/wgmma_variants.json" > "$OUT/variants_log.txt" 2>&1
      python3 benchmarks/ptxas_report.py "$OUT/mosaic_variants" --out "$OUT/ptxas_variants.json" \
        2>&1 | grep -v "^ptxas\|SASS" | head -20
      grep -E "rows,|Error" "$OUT/variants_log.txt" | cut -c1-300
      rm -rf "$OUT/mosaic_variants"; } ;;
    profile) piece profile 120 && { . benchmarks/gpu_setup.sh
      timeout $(($(left) - 5)) python3 benchmarks/wgmma_rollout_profile.py \
        $(for c in ${PROFILE_CASES:-}; do echo --case $c; done) \
        --out "$OUT/kernel_profile.json" --trace-dir "$OUT/traces" 2>&1 \
        | tee "$OUT/profile_log.txt" | grep -v Warning | cut -c1-200
      gzip -q -r "$OUT/traces" 2>/dev/null; } ;;
    pendprof) piece pendprof 80 && { . benchmarks/gpu_setup.sh
      P=$E2E_CASE; args=(); for r in ${PENDPROF_ROWS:-128 64}; do
        args+=(--profile-case "{$P, \"block_rows\": $r}"); done
      for u in ${PENDPROF_UNROLL-2}; do   # u horizon steps a loop iteration: fused across?
        args+=(--profile-case "{$P, \"block_rows\": 128, \"unroll\": $u}"); done
      timeout $(($(left) - 5)) python3 benchmarks/profile_planner.py \
        --out "$OUT/pendulum_planner_profile.jsonl" "${args[@]}" 2>&1 | grep "^profile" \
        | cut -c1-300; } ;;
    graphs) piece graphs 80 && { . benchmarks/gpu_setup.sh
      P="$E2E_CASE"', "block_rows": 128'
      for tag in default while; do flags=; [ $tag = while ] && flags=$WHILE_FLAGS
        XLA_FLAGS="$flags" timeout $(( ($(left) - 5) / 2 )) python3 benchmarks/profile_planner.py \
          --out "$OUT/graphs_$tag.jsonl" --case "{$P}" 2>&1 | grep "^sweep" \
          | sed "s/^/$tag: /" | cut -c1-300; done
      if python3 benchmarks/faster_flags.py "$OUT/graphs_default.jsonl" "$OUT/graphs_while.jsonl" \
          --gain 0.05 >> "$OUT/pending.txt"; then
        E2E_FLAGS=$WHILE_FLAGS; echo "graphs: the e2e pieces run with $WHILE_FLAGS" >> "$OUT/pending.txt"
      fi; } ;;
    train) piece train 70 && { . benchmarks/gpu_setup.sh
      for flags in "" "$WHILE_FLAGS"; do
        XLA_FLAGS="$flags" timeout $(( ($(left) - 5) / 2 )) python3 benchmarks/model_training.py \
          --seeds 1 10 --batch 32 --out "$OUT/model_training${flags:+_while}.json" 2>&1 \
          | grep "^seeds" | sed "s/^/${flags:-default flags}: /"; done; } ;;
    ahead) piece ahead 150 && for mode in off on off on; do   # ~35 s a run (a guess)
      GPU_TRAIN_LIMIT=$(( ($(left) - 10) / 2 )) bash experiments/gpu_train.sh \
        "pendulum-ahead-$mode-$SECONDS" --algo dats --env pendulum-mbbl --delay 1 --preset paper \
        --seeds 10 --trials 2 "${PLANNER[@]}" --compile-ahead $mode; done ;;
    target) piece target 230 && { . benchmarks/gpu_setup.sh
      timeout 60 python3 benchmarks/wgmma_rollout_check.py --case 128,0,2000,smem \
        --out "$OUT/wgmma_rollout_check.json" 2>&1 | grep -E "wgmma-rollout|Error" | cut -c1-300
      timeout $(( ($(left) - 5) / 3 )) python3 benchmarks/prefix_loop.py \
        --out "$OUT/prefix_loop.jsonl" 2>&1 | grep "^prefix_loop" | cut -c1-300
      W='"problem": "walker2d", "propagation": "tsinf", "particles": 20, "kernel": "wgmma-rollout"'
      W="$W"', "compute_dtype": "bfloat16", "block_rows": 128, "delay": 4, "max_delay": 4'
      timeout $(( ($(left) - 5) / 2 )) python3 benchmarks/profile_planner.py --out "$OUT/seeds.jsonl" \
        --case "{$W, \"seeds\": 10}" --case "{$W, \"seeds\": 100}" 2>&1 | grep "^sweep" | cut -c1-300
      peer; } ;;
    peer) piece peer 100 && { . benchmarks/gpu_setup.sh; peer; } ;;
    planprof) piece planprof 70 && { . benchmarks/gpu_setup.sh
      W='"problem": "walker2d", "propagation": "tsinf", "particles": 20, "kernel": "wgmma-rollout"'
      W="$W"', "compute_dtype": "bfloat16", "block_rows": 128, "delay": 4, "max_delay": 4'
      prof=(); IFS='|' read -r -a extra <<< "${PLANPROF_CASES-|, \"prepared\": true, \"plans_per_call\": 10}"
      for e in "${extra[@]}"; do prof+=(--profile-case "{$W, \"min_delay\": 4$e}"); done
      timeout $(($(left) - 5)) python3 benchmarks/profile_planner.py \
        --out "$OUT/target_planner_profile.jsonl" "${prof[@]}" 2>&1 \
        | grep "^profile" | cut -c1-700; } ;;
    outside) piece outside 150 && { . benchmarks/gpu_setup.sh
      W='"problem": "walker2d", "propagation": "tsinf", "particles": 20, "kernel": "wgmma-rollout"'
      W="$W"', "compute_dtype": "bfloat16", "block_rows": 128, "delay": 4, "max_delay": 4'
      W="$W"', "min_delay": 4'"${OUTSIDE_KEYS:-}"   # e.g. ', "draws": "kernel"'
      timeout 60 python3 benchmarks/noise_draws.py --out "$OUT/noise_draws.jsonl" 2>&1 \
        | grep "^noise" | cut -c1-300
      prof=(); ab=(--case '{}')
      for u in ${CEM_UNROLLS:-1 5}; do prof+=(--profile-case "{$W, \"top\": 60, \"cem_unroll\": $u}")
        [ "$u" = 1 ] || ab+=(--case "{\"cem_unroll\": $u}"); done
      XLA_FLAGS="--xla_dump_to=/tmp/hlo --xla_dump_hlo_as_text" timeout $(( ($(left) - 5) / 2 )) \
        python3 benchmarks/profile_planner.py --out "$OUT/outside_profile.jsonl" "${prof[@]}" \
        2>&1 | grep "^profile" | cut -c1-300
      (cd /tmp/hlo && tar czf "$OUT/hlo.tgz" $(ls -S *after_optimizations.txt | head -4))
      timeout $(($(left) - 5)) python3 benchmarks/ab_planner.py "${ab[@]}" --rounds 10 \
        --repeats 30 --same-actions 0 --out "$OUT/ab_cem_unroll.jsonl" 2>&1 \
        | grep "^ab\|differ" | cut -c1-300; } ;;
    ab) piece ab 150 && { . benchmarks/gpu_setup.sh; args=()
      [ "${AB_CHECK:-}" = none ] || timeout 90 python3 benchmarks/wgmma_rollout_check.py \
        $(for w in ${AB_CHECK:-tanh,overlap,registers,whole,full tanh,overlap,registers,whole,staggered \
          tanh,overlap,registers,whole,pipelined}; do echo --case 128,0,2000,smem,$w; done) \
        --out "$OUT/ab_check.json" 2>&1 | grep -E "wgmma-rollout|Error" | cut -c1-300
      ab='{"half_chunks": false}|{"half_chunks": true, "stagger": true}'
      ab+='|{"half_chunks": true, "stagger": "across"}'   # AB_CASES: |-separated JSON cases
      IFS='|' read -r -a cases <<< "${AB_CASES:-$ab}"
      for c in "${cases[@]}"; do args+=(--case "$c"); done
      tol=(); [ -n "${AB_TOL-0}" ] && tol=(--same-actions "${AB_TOL-0}")
      timeout $(($(left) - 5)) python3 benchmarks/ab_planner.py "${args[@]}" --rounds 10 \
        --repeats 30 "${tol[@]}" --out "$OUT/ab_planner.jsonl" 2>&1 | grep "^ab\|differ" \
        | cut -c1-300; } ;;
    fp8) piece fp8 200 && { . benchmarks/gpu_setup.sh
      t=$(($(left) - 5)); [ "$t" -gt 150 ] && t=150   # a stalled kernel would take all that is left
      timeout $t python3 benchmarks/fp8_rollout_check.py --rounds 10 \
        --variants ${FP8_VARIANTS:-states32} \
        --out "$OUT/fp8_check.json" 2>&1 | grep -E "^bf16|^fp8|Error" | cut -c1-300
      timeout 90 python3 benchmarks/wgmma_rollout_profile.py --fp8 --case 128,2,8,tanh,full \
        --case 128,2,8,tanh,staggered --trace-dir /tmp/fp8_traces \
        --out "$OUT/fp8_profile.json" 2>&1 | grep -E "^rows|compute (swish|sample)|outside" \
        | cut -c1-200
      P='"prepared": true, "plans_per_call": 10'; F='"compute_dtype": "float8_e4m3fn"'
      timeout $(($(left) - 5)) python3 benchmarks/ab_planner.py --case "{$P}" --case "{$F, $P}" \
        --case "{$F, \"stagger\": true, $P}" --rounds 10 --repeats 30 \
        --out "$OUT/fp8_ab_planner.jsonl" 2>&1 | grep "^ab\|Error" | cut -c1-300
      [ "$(left)" -gt 100 ] && timeout $(($(left) - 5)) python3 benchmarks/wgmma_rollout_check.py \
        --case 128,0,2000,smem,tanh,overlap,registers,whole,staggered \
        --plans default whole,fp8 --plans-trained walker2d-mbbl --out "$OUT/fp8_plans.json" \
        2>&1 | grep -E "^plans|model|Error" | cut -c1-400; } ;;
    states32) piece states32 200 && { . benchmarks/gpu_setup.sh
      P='"prepared": true, "plans_per_call": 10'; F='"compute_dtype": "float8_e4m3fn"'
      timeout $(( ($(left) - 5) * 2 / 3 )) python3 benchmarks/ab_planner.py --case "{$F, $P}" \
        --case "{$F, \"state_columns\": 64, $P}" --case "{$P}" --rounds 10 --repeats 30 \
        --out "$OUT/states32_ab_planner.jsonl" 2>&1 | grep "^ab\|Error" | cut -c1-300
      [ "$(left)" -gt 60 ] && timeout $(($(left) - 5)) python3 benchmarks/fp8_rollout_check.py \
        --rounds 10 --variants states32 states32+slots4 --out "$OUT/states32_check.json" 2>&1 \
        | grep -E "^bf16|^fp8|Error" | cut -c1-300; } ;;
    narrow) piece narrow 150 && { . benchmarks/gpu_setup.sh
      t=$(($(left) - 5)); [ "$t" -gt 200 ] && t=200   # a stalled kernel would take all that is left
      timeout $t python3 benchmarks/fp8_rollout_check.py --rounds 10 \
        --variants ${NARROW_VARIANTS:-states32+narrow+nocarry+late states32+narrow+late states32+narrow+nocarry states32+narrow states32+narrow+slots4 states32+narrow+linear states32+narrow+zero} \
        --out "$OUT/narrow_check.json" 2>&1 | grep -E "^bf16|^fp8|Error" | cut -c1-300
      [ "${NARROW_TRACE:-1}" = 1 ] && timeout 150 python3 benchmarks/wgmma_rollout_profile.py \
        --fp8 --fp8-layout planner --case 128,2,8,tanh,full --case 128,2,8,linear,full \
        --case 128,2,8,zero,full --case 128,2,8,tanh+carry+early,full --case 64,4,8,tanh,full \
        --out "$OUT/linear_profile.json" 2>&1 | grep -E "^rows|compute (swish|sample)|outside" \
        | cut -c1-200
      P='"prepared": true, "plans_per_call": 10'; F='"compute_dtype": "float8_e4m3fn"'
      cases=(--case "{$F, $P}" --case "{$F, \"hidden_multiple\": 64, $P}")
      [ "${NARROW_AB_CARRY:-0}" = 1 ] && cases=(--case "{$F, $P}"   # carried, early, candidates
        --case "{$F, \"carry_states\": true, \"draws\": \"kernel-early\", $P}"
        --case "{$F, \"candidate_actions\": true, $P}")
      [ "${NARROW_AB:-1}" = 1 ] && [ "$(left)" -gt 90 ] && timeout $(($(left) - 5)) \
        python3 benchmarks/ab_planner.py "${cases[@]}" \
        --rounds 10 --repeats 30 --out "$OUT/narrow_ab_planner.jsonl" 2>&1 \
        | grep "^ab\|Error\|differ" | cut -c1-300; } ;;
    paired) piece paired 300 && { . benchmarks/gpu_setup.sh
      t=$(($(left) - 5)); [ "$t" -gt 170 ] && t=170   # a stalled kernel would take all that is left
      timeout $t python3 benchmarks/fp8_rollout_check.py --rounds 10 \
        --variants states32+narrow states32+narrow+paired states32+narrow+live \
        states32+narrow+paired+live --out "$OUT/paired_check.json" 2>&1 \
        | grep -E "^bf16|^fp8|Error" | cut -c1-300
      timeout 120 python3 benchmarks/wgmma_rollout_profile.py --fp8 --fp8-layout planner \
        --case 128,2,8,tanh+carry+early,full --case 128,2,8,tanh+carry+early+paired,full \
        --case 128,2,8,tanh+carry+early+live,full \
        --out "$OUT/paired_profile.json" 2>&1 | grep -E "^rows|compute (swish|sample|draws)|outside" \
        | cut -c1-200
      P='"prepared": true'; F='"compute_dtype": "float8_e4m3fn"'
      [ "$(left)" -gt 90 ] && timeout $(($(left) - 5)) python3 benchmarks/ab_planner.py \
        --case "{$F, $P, \"plans_per_call\": 10}" \
        --case "{$F, $P, \"plans_per_call\": 10, \"paired_draws\": true}" \
        --case "{$F, $P, \"plans_per_call\": 10, \"live_units\": true}" \
        --case "{$F, $P, \"plans_per_call\": 10, \"paired_draws\": true, \"live_units\": true}" \
        --case "{$F, $P, \"plans_per_call\": 50}" --rounds 10 --repeats ${PAIRED_REPEATS:-20} \
        --out "$OUT/paired_ab_planner.jsonl" 2>&1 | grep "^ab\|Error\|differ" \
        | cut -c1-300; } ;;
    fp8e2e) piece fp8e2e 250 && for d in bfloat16 float8_e4m3fn; do
      [ $d = bfloat16 ] && k=2 || k=1          # half the time left for the first
      E2E_PARTS=walker E2E_WALKER_SEEDS=1 E2E_WALKER_LIMIT=$(( ($(left) - 10) / k )) \
        bash benchmarks/gpu_e2e.sh --propagation tsinf --particles 20 \
        --planner-kernel wgmma-rollout --planner-dtype $d --planner-block-rows 128 2>&1 | tail -n 6
      mkdir -p "$OUT/fp8e2e_$d" && mv "$OUT"/walker2d-mbbl_seeds1.* "$OUT/fp8e2e_$d/" 2>/dev/null
    done ;;
    nsample) piece nsample 150 && { . benchmarks/gpu_setup.sh
      t=$(($(left) - 5)); [ "$t" -gt 150 ] && t=150   # a stalled kernel would take all that is left
      D=states32+narrow+paired+live
      timeout $t python3 benchmarks/fp8_rollout_check.py --rounds 10 \
        --variants $D $D+narrowsample $D+slots4 $D+narrowsample+slots4 \
        --out "$OUT/nsample_check.json" 2>&1 | grep -E "^bf16|^fp8|Error" | cut -c1-300
      D=tanh+carry+early+paired+live
      [ "$(left)" -gt 60 ] && timeout $(($(left) - 5)) python3 benchmarks/wgmma_rollout_profile.py \
        --fp8 --fp8-layout planner --case 128,2,8,$D,full --case 128,2,8,$D+narrowsample,full \
        --out "$OUT/nsample_profile.json" 2>&1 | grep -E "^rows|compute (swish|sample|draws)|outside" \
        | cut -c1-200; } ;;
    defaults) piece defaults 150 && { . benchmarks/gpu_setup.sh
      P='"prepared": true'; F='"compute_dtype": "float8_e4m3fn"'
      timeout $(($(left) - 5)) python3 benchmarks/ab_planner.py \
        --case "{$F, $P, \"plans_per_call\": 10}" \
        --case "{$F, $P, \"plans_per_call\": 10, \"paired_draws\": false, \"live_units\": false}" \
        --case "{$F, $P, \"plans_per_call\": 50}" --rounds 10 --repeats ${DEFAULTS_REPEATS:-20} \
        --out "$OUT/defaults_ab_planner.jsonl" 2>&1 | grep "^ab\|Error" | cut -c1-300; } ;;
    actions) piece actions 40 && { . benchmarks/gpu_setup.sh
      timeout $(($(left) - 5)) python3 benchmarks/fp8_actions.py --out "$OUT/fp8_actions.jsonl" \
        2>&1 | grep -E "^actions|Error" | cut -c1-300; } ;;
    poly) piece poly 150 && { . benchmarks/gpu_setup.sh
      t=$(($(left) - 5)); [ "$t" -gt 200 ] && t=200   # a stalled kernel would take all that is left
      timeout $t python3 benchmarks/fp8_rollout_check.py --rounds 10 \
        --variants ${POLY_VARIANTS:-poly-f16 half-poly} \
        --out "$OUT/poly_check.json" 2>&1 | grep -E "^bf16|^fp8|Error" | cut -c1-300; } ;;
    turns) piece turns 250 && { . benchmarks/gpu_setup.sh
      timeout 150 python3 benchmarks/fp8_rollout_check.py --rounds 8 --bf16-turns \
        --out "$OUT/bf16_turns.json" 2>&1 | grep -E "^bf16|^fp8|Error" | cut -c1-300
      P='"prepared": true, "plans_per_call": 10'
      [ "$(left)" -gt 100 ] && timeout $(($(left) - 5)) python3 benchmarks/ab_planner.py \
        --case "{$P}" --case "{\"turns\": true, $P}" \
        --case "{\"turns\": true, \"half_chunks\": false, $P}" --rounds 10 --repeats 30 \
        --out "$OUT/bf16_turns_ab_planner.jsonl" 2>&1 | grep "^ab\|Error" | cut -c1-300; } ;;
    fp8sass) piece fp8sass 80 && { . benchmarks/gpu_setup.sh; mkdir -p /tmp/fp8dump
      # the card has ptxas but no nvdisasm: carry .whl-tools (pip download nvidia-cuda-nvdisasm)
      ls .whl-tools/*.whl >/dev/null 2>&1 && python3 -m pip install -q --no-index --no-deps \
        --no-compile --target /tmp/tools .whl-tools/*.whl && export PATH=/tmp/tools/nvidia/cu13/bin:$PATH
      MOSAIC_GPU_DUMP_PTXAS=1 MOSAIC_GPU_DUMP_SASS=1 MOSAIC_GPU_DUMP_PTX=1 MOSAIC_GPU_DUMP_TO=/tmp/fp8dump \
      timeout $(($(left) - 10)) python3 benchmarks/fp8_rollout_check.py --rounds 2 \
        --variants ${FP8SASS_VARIANTS:-tanh-f16} --out "$OUT/fp8sass_check.json" \
        > "$OUT/fp8sass_log.txt" 2>&1
      if ! ls /tmp/fp8dump | grep -qi sass && command -v nvdisasm >/dev/null; then
        ptxas=$(find / -name ptxas -type f 2>/dev/null | head -1)   # SASS from the dumped PTX
        for f in /tmp/fp8dump/*.ptx; do "$ptxas" -arch=sm_90a -o "${f%.ptx}.cubin" "$f" &&
          nvdisasm "${f%.ptx}.cubin" > "${f%.ptx}.sass"; done; fi
      python3 benchmarks/ptxas_report.py /tmp/fp8dump "$OUT/fp8sass_log.txt" \
        --out "$OUT/fp8_ptxas.json" 2>&1 | cut -c1-600 | head -20
      grep -E "^bf16|^fp8|Error" "$OUT/fp8sass_log.txt" | cut -c1-300
      ls -la /tmp/fp8dump | head -30 > "$OUT/fp8dump_list.txt"
      (cd /tmp/fp8dump && tar czf "$OUT/fp8_sass.tgz" $(ls | grep -iE "sass|ptx$" | head -8)); } ;;
    statebuf) piece statebuf 90 && { . benchmarks/gpu_setup.sh
      timeout $(($(left) - 5)) python3 benchmarks/wgmma_rollout_check.py --rounds 10 \
        --case 128,0,2000,smem,tanh,overlap,registers,whole,staggered \
        --case 128,0,2000,smem,tanh,overlap,registers,whole,staggered,rowmajor \
        --out "$OUT/statebuf.json" 2>&1 | grep -E "wgmma-rollout|Error" | cut -c1-400; } ;;
    plans) piece plans 150 && { . benchmarks/gpu_setup.sh
      timeout $(($(left) - 5)) python3 benchmarks/wgmma_rollout_check.py \
        --case 128,0,2000,smem,tanh,overlap,registers,whole,staggered \
        --plans ${PLAN_CHUNKS:-default whole pipelined} ${PLANS_TRAINED:+--plans-trained "$PLANS_TRAINED"} \
        --out "$OUT/plans.json" 2>&1 \
        | grep -E "^plans|wgmma-rollout|Error" | cut -c1-300; } ;;
    walker) piece walker 330 && E2E_PARTS=walker E2E_WALKER_LIMIT=$(( ($(left) - 10) / 2 )) \
      bash benchmarks/gpu_e2e.sh "${PLANNER[@]}" "${FAST[@]}" --planner-unroll "$E2E_UNROLL" \
      2>&1 | tail -n 12 ;;
    unroll) piece unroll 80 && { . benchmarks/gpu_setup.sh
      args=(); for u in ${UNROLLS:-1 2 5 10}; do
        args+=(--case "{$E2E_CASE, \"block_rows\": 128, \"unroll\": $u}"); done
      timeout $(($(left) - 5)) python3 benchmarks/profile_planner.py --out "$OUT/unroll.jsonl" \
        "${args[@]}" 2>&1 | grep "^sweep" | cut -c1-300
      if u=$(python3 benchmarks/pick_case.py "$OUT/unroll.jsonl" --key unroll --calls 10000 \
          2>> "$OUT/pending.txt"); then
        E2E_UNROLL=$u; echo "unroll: the e2e pieces plan with --planner-unroll $u" >> "$OUT/pending.txt"
      fi; } ;;
    startup) piece startup 60 && { . benchmarks/gpu_setup.sh
      timeout $(($(left) - 5)) python3 benchmarks/startup.py --out "$OUT/startup.json" -- \
        "${E2E_RUN[@]}" "${FAST[@]}" --planner-unroll "$E2E_UNROLL" 2>&1 | grep "^startup"; } ;;
    e2efast|e2e) piece $p 200 && { opts=(--planner-swish exact --planner-mma serial)
      [ $p = e2efast ] && opts=("${FAST[@]}")
      XLA_FLAGS="$E2E_FLAGS" GPU_TRAIN_LIMIT=$(($(left) - 15)) bash experiments/gpu_train.sh \
        "pendulum-$p" "${E2E_RUN[@]}" "${opts[@]}" --planner-unroll "$E2E_UNROLL"; } ;;
    table1) piece table1 190 && GPU_TRAIN_CMD=transfer GPU_TRAIN_LIMIT=$(($(left) - 15)) \
      bash experiments/gpu_train.sh table1 --env pendulum-mbbl --preset paper --trials 9 \
      --seeds 10 --train-delays 1 2 4 8 --test-delays 1 2 4 8 16 "${PLANNER[@]}" ;;
    wpets) piece wpets 200 && GPU_TRAIN_LIMIT=$(($(left) - 15)) bash experiments/gpu_train.sh \
      wpets-d1 --algo wpets --env pendulum --delay 1 --preset paper --seeds 10 "${PLANNER[@]}" ;;
    plant) piece plant 350 && . benchmarks/gpu_setup.sh && timeout $(($(left) - 5)) python3 -c "
import json, jax, sys; from dats_jax import benchmarking
rows = [benchmarking.env_stepping(e, 1, 1000, contacts=c, solver=s)
        for e in ('walker2d-mbbl', 'ant-mbbl')
        for c, s in (('gymnasium', 'converged'), ('gymnasium', 'brax'), ('brax', 'brax'))]
json.dump({'device': str(jax.devices()[0]), 'jax': jax.__version__, 'commit': '$DATS_COMMIT',
           'rows': rows}, open('$OUT/plant.json', 'w'), indent=1)
for r in rows: print(r['env'], r['options'], round(r['ms_per_step'], 4), 'ms/step, compile',
                     round(r['compile_s'], 1), 's')" 2>&1 | tee "$OUT/plant_log.txt" ;;
    oracle) piece oracle 370 && . benchmarks/gpu_setup.sh && resume_oracle \
      && timeout $(($(left) - 5)) python3 experiments/oracle_horizon.py --env walker2d-mbbl \
      --delays ${ORACLE_DELAY:-1} --horizons 15 --population 100 --iterations 3 --episodes 4 \
      --steps 300 --falls --out "$OUT/oracle_walker2d.json" --resume \
      --obs-out "$OUT/oracle_walker2d_obs.npz" 2>&1 | tee "$OUT/oracle_log.txt" ;;
    oracle30) piece oracle30 460 && . benchmarks/gpu_setup.sh && resume_oracle \
      && timeout $(($(left) - 5)) python3 experiments/oracle_horizon.py --env walker2d-mbbl \
      --delays ${ORACLE_DELAY:-8} --horizons 30 --episodes 4 --steps 120 --falls \
      --out "$OUT/oracle30_walker2d.json" --resume \
      --obs-out "$OUT/oracle30_walker2d_obs.npz" 2>&1 | tee "$OUT/oracle30_log.txt" ;;
    *) echo "unknown piece $p (fp8e2e, nsample, paired, defaults, actions, narrow, rollout, ptxas, fastplan, variants, profile, pendprof, graphs, train, ahead, target, peer, planprof, outside, ab, fp8, turns, fp8sass, statebuf, plans, walker, unroll, startup, e2efast, e2e, table1, wpets, plant, oracle, oracle30)" >&2; exit 2 ;;
  esac
done
echo "done at $SECONDS s" >> "$OUT/pending.txt"
cat "$OUT/pending.txt"
# A call brings back at most 8 files: past that, everything but the archives goes into
# results.tgz (and traces/ into traces.tgz), unpacked here with tar xzf.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  [ -d "$OUT/traces" ] && tar czf "$OUT/traces.tgz" -C "$OUT" traces && rm -rf "$OUT/traces"
  (cd "$OUT" && find . -type f ! -name '*.tgz' -printf '%P\n' > /tmp/pending_files \
    && tar czf results.tgz -T /tmp/pending_files && xargs -d '\n' rm -f < /tmp/pending_files \
    && find . -mindepth 1 -type d -empty -delete)
fi
exit 0
