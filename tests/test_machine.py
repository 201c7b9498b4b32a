"""The CPU by name (gtrl_common.machine) and the study report's machine line, on /proc/cpuinfo
texts written out by hand."""
from gtrl_common.machine import cpu_model
from eval.study.report import machine_line

AMD = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: {family}
model\t\t: {model}
model name\t: AMD EPYC

processor\t: 1
vendor_id\t: AuthenticAMD
model name\t: another one
"""
INTEL = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 143
model name\t: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz
"""


def test_amd_generation_from_family_and_model():
    assert cpu_model(AMD.format(family=25, model=17)) == "AMD EPYC (Zen 4)"     # Genoa
    assert cpu_model(AMD.format(family=25, model=1)) == "AMD EPYC (Zen 3)"      # Milan
    assert cpu_model(AMD.format(family=26, model=2)) == "AMD EPYC (Zen 5)"      # Turin
    assert cpu_model(AMD.format(family=23, model=49)) == "AMD EPYC"            # Zen 2: no map


def test_named_model_kept_and_first_processor_only():
    assert cpu_model(INTEL) == "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz"
    named = AMD.format(family=25, model=17).replace("AMD EPYC", "AMD Ryzen 9 7950X  (Zen 4)", 1)
    assert cpu_model(named) == "AMD Ryzen 9 7950X (Zen 4)"                   # no second "(Zen 4)"


def test_no_cpuinfo_falls_back_to_platform():
    assert cpu_model("") != ""


def test_machine_line():
    cpu = {"device": "cpu: cpu", "devices": 1, "cpu": "x86_64", "cpu_count": 2}
    assert machine_line({**cpu, "cpu_model": "AMD EPYC (Zen 4)"}) == "2-core AMD EPYC (Zen 4), no GPU"
    assert machine_line(cpu) == "2-core x86_64, no GPU"       # a study written before cpu_model
    gpus = {"device": "gpu: NVIDIA H100 80GB HBM3", "devices": 4, "cpu_model": "Intel Xeon",
            "cpu_count": 64}
    assert machine_line(gpus) == "4 × NVIDIA H100 80GB HBM3 (64-core Intel Xeon host)"
    assert machine_line({**gpus, "devices": 1}) == "NVIDIA H100 80GB HBM3 (64-core Intel Xeon host)"
