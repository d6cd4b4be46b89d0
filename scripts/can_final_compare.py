"""Can final comparison with the step lists fixed from the (interrupted) search: see results/robomimic_can/search.md."""
import platform
from pathlib import Path
from rtidp.evaluate.compare import Row, compare, format_markdown, write_outputs
from rtidp.sampling.factory import SamplerSpec



def main() -> None:
    raw, scaled = "checkpoints/can.safetensors", "checkpoints/can_scale.safetensors"
    clip = tuple(range(10, -1, -1))
    rows = [
        Row("DP (DDPM-100, 8 actions)", SamplerSpec("ddpm"), 8, raw),
        Row("DDIM-11 cold, 1 action", SamplerSpec("ddim", 11), 1, raw),
        Row("RTI-clip [10..0] (automatic K')", SamplerSpec("rti", rti_steps=clip, clip_factor=10.0), 1, raw),
        Row("RTI-scale [0] (automatic K')", SamplerSpec("rti", rti_steps=(0,)), 1, scaled),
    ]
    results = compare(raw, rows, 50, 100000, 2, 100)
    header = ("robosuite can (PickPlaceCan; Panda, OSC_POSE delta, 20 Hz), scripted demonstrations; 50 episodes (seeds "
              "100000..100049), cap 400 steps; score = success. Step lists: the automatic K' of `rtidp tune-k` for each "
              "policy (the search on seeds 200000.. was cut short for time: search.md). Latency: batch 1, "
              f"{platform.machine()} CPU, 2 threads, eager, after warm-up. Command: `python scripts/can_final_compare.py`\n")
    write_outputs(results, Path("results/robomimic_can"), header)
    print(format_markdown(results))


if __name__ == "__main__":
    main()
