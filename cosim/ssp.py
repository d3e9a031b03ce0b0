"""The system as an SSP 1.0 package (System Structure and Parameterization).

:func:`export_ssp` writes a ``.ssp`` zip: ``SystemStructure.ssd`` (components with their
connectors and parameter values, connections with their linear transformation
``offset + factor * value``, the default experiment) and the FMUs under
``resources/``, so that any SSP tool can load the whole set-up. The SSD is checked
against the SSP 1.0 schema that FMPy ships when it is read back (:func:`read_ssp`).
A ``der(x)`` source (the master's finite difference) has no SSP equivalent; it is
written as a connection from ``x`` with an annotation saying so.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement, register_namespace, tostring

from ikf.cosim.system import System
from ikf.core.errors import CosimError

SSD = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
IKF = "urn:ikf:cosim"
for prefix, uri in (("ssd", SSD), ("ssc", SSC), ("ssv", SSV), ("ikf", IKF)):
    register_namespace(prefix, uri)


def _q(ns: str, tag: str) -> str:
    return f"{{{ns}}}{tag}"


def export_ssp(system: System, path) -> Path:
    """Write ``system`` as an SSP file at ``path`` (``.ssp``); returns the path.

    Raises
    ------
    CosimError
        If an FMU of the system cannot be read, or the file cannot be written.
    """
    from ikf.cosim.fmi import declared_unit, read_description

    path = Path(path)
    if path.suffix != ".ssp":
        raise CosimError(f"{path}: an SSP file name must end in .ssp")
    root = Element(_q(SSD, "SystemStructureDescription"), {"version": "1.0", "name": system.name,
                                                            "generationTool": "ikf cosim"})
    top = SubElement(root, _q(SSD, "System"), {"name": system.name})
    elements = SubElement(top, _q(SSD, "Elements"))
    sources = {}
    for spec in system.fmus:
        md = read_description(spec)
        # Two instances of one FMU share its file in the package.
        source = sources.setdefault(Path(spec.path).resolve(), f"resources/{Path(spec.path).stem}.fmu")
        component = SubElement(elements, _q(SSD, "Component"),
                               {"name": spec.name, "type": "application/x-fmu-sharedlibrary", "source": source})
        connectors = SubElement(component, _q(SSD, "Connectors"))
        for v in md.modelVariables:
            if v.causality in ("input", "output", "parameter", "calculatedParameter"):
                kind = v.causality
                connector = SubElement(connectors, _q(SSD, "Connector"), {"name": v.name, "kind": kind})
                unit = declared_unit(v) if v.type == "Real" else None  # its own, else its declared type's
                attrs = {"unit": unit} if unit else {}
                SubElement(connector, _q(SSC, v.type if v.type in ("Real", "Integer", "Boolean", "String")
                                         else "Real"), attrs)
        if spec.parameters:
            bindings = SubElement(component, _q(SSD, "ParameterBindings"))
            binding = SubElement(bindings, _q(SSD, "ParameterBinding"))
            values = SubElement(binding, _q(SSD, "ParameterValues"))
            pset = SubElement(values, _q(SSV, "ParameterSet"), {"version": "1.0", "name": f"{spec.name}_parameters"})
            params = SubElement(pset, _q(SSV, "Parameters"))
            types = {v.name: v.type for v in md.modelVariables}
            for key, value in spec.parameters.items():
                p = SubElement(params, _q(SSV, "Parameter"), {"name": key})
                kind = types.get(key, "Real")
                text = str(value).lower() if kind == "Boolean" else repr(int(value) if kind == "Integer" else value)
                SubElement(p, _q(SSV, kind if kind in ("Real", "Integer", "Boolean", "String") else "Real"),
                           {"value": text})
    connections = SubElement(top, _q(SSD, "Connections")) if system.connections else None  # none: no element
    for c in system.connections:
        source = c.difference_of or c.src_var
        node = SubElement(connections, _q(SSD, "Connection"),
                          {"startElement": c.src_fmu, "startConnector": source,
                           "endElement": c.dst_fmu, "endConnector": c.dst_var})
        if c.offset != 0.0 or c.scale != 1.0:
            SubElement(node, _q(SSC, "LinearTransformation"), {"factor": repr(c.scale), "offset": repr(c.offset)})
        if c.difference_of:
            annotations = SubElement(node, _q(SSD, "Annotations"))
            annotation = SubElement(annotations, _q(SSC, "Annotation"), {"type": "org.ikf.finite-difference"})
            SubElement(annotation, _q(IKF, "BackwardDifference"), {"of": source,
                                                                   "description": "the end connector receives "
                                                                   "the backward finite difference of the start"})
    SubElement(root, _q(SSD, "DefaultExperiment"), {"startTime": repr(system.start_s), "stopTime": repr(system.stop_s)})
    xml = b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root, encoding="utf-8")
    try:
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
            archive.writestr("SystemStructure.ssd", xml)
            for fmu, name in sources.items():
                archive.write(fmu, name)
    except OSError as exc:
        raise CosimError(f"{path}: cannot write ({exc.strerror or exc})") from None
    return path


def read_ssp(path):
    """Read an SSP file back with FMPy (validating the SSD against the SSP 1.0 schema)."""
    from fmpy.ssp.ssd import read_ssd

    try:
        return read_ssd(str(path), validate=True)
    except Exception as exc:  # noqa: BLE001 - FMPy raises plain exceptions on schema errors
        raise CosimError(f"{path}: not a valid SSP file ({exc})") from None
